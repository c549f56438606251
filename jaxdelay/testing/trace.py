"""A kernel run that keeps the regulator's whole state per step, to check the paper's invariants on the kernel.

``kernel_trace`` runs the JAX kernel (``jaxdelay.loop.kernel.step``, the code the sweeps run) and returns, per
step, the paper's regulator's whole state (``beta_hat_k``, ``P_k``, ``P_k^-1``, ``zeta_k``) beside the
``Trajectory`` fields.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import numpy as np

from jaxdelay.loop import kernel
from jaxdelay.loop.batching import batched
from jaxdelay.loop.controllers import covariance
from jaxdelay.loop.inputs import build_draws
from jaxdelay.loop.simulate import Trajectory
from jaxdelay.model.config import RegulatorConfig
from jaxdelay.model.plant import DiscretePlant
from jaxdelay.options import Scenario

__all__ = ["KernelTrace", "kernel_trace"]


class KernelTrace(NamedTuple):
    """A kernel run with the regulator's whole state per step (numpy; a leading draw axis in a batch).

    ``trajectory`` is what ``simulate`` returns (its fields also read directly: ``trace.x``); indexed by step
    k, the paper's regulator's state after step k: ``beta`` (``beta_hat_k`` of (13), length ``n - 1``), ``P``
    (``P_k`` of (18), ``n x n``; for ``rls="ud"`` reassembled from the factors), ``P_inv`` (``P_k^-1`` as the
    kernel accumulates it for V) and ``zeta`` (``zeta_k`` of (6)). Vectors are padded to ``n`` (default
    ``p_max + 3``); ``mask`` marks each draw's own ``p + 3`` entries, ``theta_true`` is the true theta of
    (6)-(7) (meaningful where ``representable``) and ``P0`` is the (padded) initial covariance.
    """

    trajectory: Trajectory
    beta: np.ndarray
    P: np.ndarray
    P_inv: np.ndarray
    zeta: np.ndarray
    mask: np.ndarray
    theta_true: np.ndarray
    representable: np.ndarray
    P0: np.ndarray

    def __getattr__(self, name):
        # Only reached for names that are not fields: the trajectory's (x, u, eta, ...).
        if name in Trajectory._fields:
            return getattr(self.trajectory, name)
        raise AttributeError(f"KernelTrace has no attribute {name!r}")


@partial(jax.jit, static_argnames=("n_steps", "history_length", "scenario"))
def _trace_batch(params, start, *, n_steps, history_length, scenario):
    def one(params, start):
        def body(state, w):
            new, info, _ = kernel.step(params, None, scenario, state, w)
            regulator = new.controller
            return new, (info, regulator._replace(P=covariance(regulator.P, scenario.options.rls)))

        init = kernel.initial_state(params, start, None, scenario, history_length)
        _, out = jax.lax.scan(body, init, None, length=n_steps)
        return out

    return batched(one)(params, start)


def kernel_trace(
    plant: DiscretePlant,
    config: RegulatorConfig,
    x0,
    n_steps: int,
    *,
    n: int | None = None,
    history_length: int | None = None,
) -> KernelTrace:
    """Run the JAX kernel like ``simulate`` (the paper's regulator) and keep its state at every step.

    ``n`` (padded vector length, ``>= p_max + 3``) and ``history_length`` (``>= max d + 2``) default to the
    smallest that fit; fixing them across calls (as a sweep does) lets one compiled kernel serve every
    call with the same batch size and horizon. Under ``jax.disable_jit()`` the kernel runs op by op, so a
    monkeypatched ``jaxdelay.model.regulator`` function takes effect (the mutation tests use this).
    """
    if not (isinstance(n_steps, (int, np.integer)) and n_steps >= 1):
        raise ValueError(f"n_steps must be a whole number >= 1, got {n_steps!r}")
    params, start, history_length, batch = build_draws(plant, config, x0, n=n, history_length=history_length)
    scenario = Scenario(options=config.options)
    with np.errstate(all="ignore"):
        info, state = jax.device_get(
            _trace_batch(params, start, n_steps=int(n_steps), history_length=history_length, scenario=scenario)
        )
    fields = (
        Trajectory(*info),
        state.beta,
        state.P,
        state.P_inv,
        state.zeta,
        np.asarray(params.mask),
        np.asarray(params.theta_true),
        np.asarray(params.representable),
        np.asarray(start.P0),
    )
    if batch is None:
        fields = jax.tree.map(lambda field: np.asarray(field)[0], fields)
    return KernelTrace(*fields)
