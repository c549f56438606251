"""The closed loop's data: per-draw inputs, the scan carry, and what a step emits.

Every type is a NamedTuple of arrays, so it is a pytree that ``jax.jit``, ``jax.lax.scan`` and the batching of
``jaxdelay.loop.batching`` pass through as it is. Shapes are given for one draw; a batch adds a trailing draw
axis inside the kernel (batch-last, see ``jaxdelay.model.regulator``) and a leading one outside it.
Vectors are padded to ``n = p_max + 3`` so that draws with different delay bounds share one kernel.
"""

from __future__ import annotations

from typing import NamedTuple

import jax

__all__ = [
    "DrawParams",
    "FixedDelayState",
    "LoopState",
    "MultiModelState",
    "PlantState",
    "RegulatorState",
    "Start",
    "StepInfo",
    "StressParams",
    "SwitchingState",
]


class DrawParams(NamedTuple):
    """One draw's plant and regulator settings."""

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
    # A higher-order plant (``jaxdelay.model.plant.SampledStateSpace``) that runs instead of (5), whose phi,
    # gamma1, gamma2 are then its first-order part's; None for the paper's plant (4), and then not in the kernel.
    plant: object = None


class Start(NamedTuple):
    """A draw's initial conditions."""

    x0: jax.Array  # shape=(): initial state
    P0: jax.Array  # shape=(n, n): initial covariance of (18), padded with an identity block
    P0_inv: jax.Array  # shape=(n, n): its inverse, for V (24); computed on the host, so the kernel calls no LAPACK
    theta0: jax.Array  # shape=(n,): initial estimate before L, padded with zeros
    factors0: tuple = ()  # (U0 (n, n), d0 (n,)) with P0 = U0 diag(d0) U0' for rls="ud"; () otherwise


class StressParams(NamedTuple):
    """Per-draw stress settings and ``fixed_delay_rls``'s ``d_hat`` (``jaxdelay.loop.stresses``)."""

    d_hat: jax.Array  # shape=(), int: the delay fixed_delay_rls assumes
    noise_std: jax.Array  # shape=(), float >= 0
    noise_key: jax.Array  # shape=(2,), uint32: raw threefry key of the draw's noise stream
    u_max: jax.Array  # shape=(), float > 0 (inf: no saturation)
    drift: jax.Array  # shape=(), float: da/dt
    a: jax.Array  # shape=(), float: continuous plant (4), read only with drift
    b: jax.Array  # shape=()
    tau: jax.Array  # shape=()
    T: jax.Array  # shape=()
    change_step: jax.Array  # shape=(), int: first step with the new delay (stresses.NEVER: no change)
    d_after: jax.Array  # shape=(), int
    jitter_lo: jax.Array  # shape=(), int: each packet's delay is uniform on jitter_lo .. jitter_hi steps
    jitter_hi: jax.Array  # shape=(), int
    jitter_key: jax.Array  # shape=(2,), uint32: raw threefry key of the draw's packet-delay stream
    ramp_from: jax.Array  # shape=(), int: the packet delay at step 0 of the ramp
    ramp_to: jax.Array  # shape=(), int: the packet delay at the last step
    disturbance_const: jax.Array  # shape=(), float: e_k = const + sine sin(freq k T) + random r_k
    disturbance_sine: jax.Array  # shape=(), float >= 0
    disturbance_freq: jax.Array  # shape=(), float >= 0, rad/s
    disturbance_random: jax.Array  # shape=(), float >= 0
    disturbance_key: jax.Array  # shape=(2,), uint32: raw threefry key of the draw's r_k stream
    disturbance_state: jax.Array  # shape=(), bool: e_k enters the state (else the input)


class RegulatorState(NamedTuple):
    """What the paper's regulator carries from step k-1 into step k."""

    theta_hat: jax.Array  # shape=(n,): theta_hat_{k-1}
    beta: jax.Array  # shape=(n-1,): beta_hat_{k-1}, from theta_hat_{k-1} by (13)
    P: object  # P_{k-1} of (18), shape (n, n); for rls="ud" its factors (U (n, n), d (n,))
    P_inv: object  # shape=(n, n): P_{k-1}^-1, accumulated for V (24) only; None without Lyapunov metrics
    zeta: jax.Array  # shape=(n,): zeta_{k-1} of (6)
    working: object  # shape=(n+1,), bool: the metric projection's working set, its warm start; None for paper's L


class FixedDelayState(NamedTuple):
    """What ``fixed_delay_rls`` carries."""

    theta: jax.Array  # shape=(3,): [phi_hat, gamma1_hat, gamma2_hat]_{k-1}, phi_hat guarded
    P: object  # P_{k-1} of (18) for the 3-parameter model, shape (3, 3); for rls="ud" its factors
    regressor: jax.Array  # shape=(3,): [x_{k-1}, u_{k-1-d_hat}, u_{k-2-d_hat}] (0 before step 1)


class MultiModelState(NamedTuple):
    """What ``multi_model`` carries: ``M = p_max + 1`` estimators of ``fixed_delay_rls``'s kind, ``d_hat = j``."""

    theta: jax.Array  # shape=(M, 3): each model's [phi_hat, gamma1_hat, gamma2_hat]_{k-1}
    P: jax.Array  # shape=(M, 3, 3): each model's P_{k-1} of (18)
    regressor: jax.Array  # shape=(M, 3): [x_{k-1}, u_{k-1-j}, u_{k-2-j}] of model j
    index: jax.Array  # shape=(M,): J_j, the exponentially weighted squared prediction error
    active: jax.Array  # shape=(), int: the model whose law is applied


class SwitchingState(NamedTuple):
    """What ``switching`` carries: ``multi_model``'s bank and index, and how long the active model has run."""

    theta: jax.Array  # shape=(M, 3): each model's [phi_hat, gamma1_hat, gamma2_hat]_{k-1}
    P: jax.Array  # shape=(M, 3, 3): each model's P_{k-1} of (18)
    regressor: jax.Array  # shape=(M, 3): [x_{k-1}, u_{k-1-j}, u_{k-2-j}] of model j
    index: jax.Array  # shape=(M,): J_j, the exponentially weighted normalised squared prediction error
    active: jax.Array  # shape=(), int: the model whose law is applied
    held: jax.Array  # shape=(), int: the steps the active model has been applied since it became active


class PlantState(NamedTuple):
    """The plant's own state: its input history is separate from zeta, so d > p runs."""

    x: jax.Array  # shape=(): x_k; for a higher-order plant its output y_k = c' z_k, what the regulator measures
    u_history: jax.Array  # shape=(d_max+2,): [u_{k-1}, u_{k-2}, ...]
    z: object = None  # shape=(order,): a higher-order plant's state z_k; None for the paper's plant (4)


class LoopState(NamedTuple):
    """The scan carry."""

    k: jax.Array  # shape=(), int: the step about to run (one scalar for a whole batch)
    controller: object  # the controller's state (its init's pytree: RegulatorState, FixedDelayState, ...)
    plant: PlantState
    commanded: object = None  # shape=(memory,): [u_{k-1}, u_{k-2}, ...] as commanded; None if the controller reads none


class StepInfo(NamedTuple):
    """What one step emits (the scan's output, not its carry); every field is indexed by step k."""

    x: jax.Array  # shape=(): x_k, the plant's true state
    u: jax.Array  # shape=(): u_k, the input applied at step k (after any saturation)
    eta: jax.Array  # shape=(): eta_k of (8)
    eta_hat: jax.Array  # shape=(): eta_hat_k of (9)
    theta_hat: jax.Array  # shape=(n,): theta_hat_k after L
    V: jax.Array  # shape=(): V_k of (24); NaN where the plant is not representable
    projected: jax.Array  # shape=(), bool: L changed the RLS estimate at step k
