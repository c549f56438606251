"""The closed loop as one pure ``jax.lax.scan`` kernel: one step of controller, stresses and plant, rolled out.

One step k (``step``): the controller (``jaxdelay.loop.controllers``) sees ``x_k`` (plus noise), commands
``u_k``; the actuator applies it (clipped, with saturation); the plant (5) moves to ``x_{k+1}`` with its
step-k parameters (drift, a delay change). ``rollout`` scans it and returns every step's ``StepInfo``;
``rollout_metrics`` folds each step into the per-draw accumulator (``jaxdelay.loop.accumulate``) and keeps
no trajectory. Both are written for one draw and run on batches through ``jaxdelay.loop.batching``.

Everything static is one ``jaxdelay.options.Scenario`` (controller, projection, form of (18), stresses,
Lyapunov metrics), plus the shapes: ``n = p_max + 3``, the plant's input-history length and the horizon.
Each distinct combination is its own compiled kernel, and what a scenario leaves out is not in it.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from jaxdelay.loop import accumulate, stresses
from jaxdelay.loop.batching import batched, block_size, gather
from jaxdelay.loop.controllers import CONTROLLERS
from jaxdelay.loop.state import DrawParams, LoopState, PlantState, Start, StepInfo, StressParams
from jaxdelay.options import Scenario

__all__ = [
    "batch_metrics",
    "batch_rollout",
    "initial_state",
    "plant_step",
    "rollout",
    "rollout_batch",
    "rollout_metrics",
    "step",
]


def initial_state(
    params: DrawParams, start: Start, stress: StressParams | None, scenario: Scenario, history_length: int
) -> LoopState:
    """The state before step 0: the controller's initial state, a plant at ``x0`` with zero input history."""
    x0 = jnp.asarray(start.x0, dtype=start.theta0.dtype)
    memory = max(history_length, params.mask.shape[0])
    controller = CONTROLLERS[scenario.controller].init(params, start, stress, scenario, memory)
    plant = PlantState(x=x0, u_history=jnp.zeros((history_length, *x0.shape), dtype=x0.dtype))
    # k is the same for every draw of a batch: one scalar, not one per draw.
    return LoopState(k=jnp.zeros((), dtype=jnp.int64), controller=controller, plant=plant)


def plant_step(params: DrawParams, plant: PlantState, u) -> PlantState:
    """The plant (5): ``x_{k+1} = phi x_k + gamma1 u_{k-d} + gamma2 u_{k-d-1}``."""
    history = jnp.concatenate([u[None], plant.u_history[:-1]])  # [u_k, u_{k-1}, ...]
    x_next = (
        params.phi * plant.x + params.gamma1 * gather(history, params.d) + params.gamma2 * gather(history, params.d + 1)
    )
    return PlantState(x=x_next, u_history=history)


def step(params: DrawParams, stress: StressParams | None, scenario: Scenario, state: LoopState, w):
    """One closed-loop step k: ``(state_{k+1}, StepInfo_k, whether the actuator clipped u_k)``.

    ``w`` is this step's standard normal (read only with noise); the clip flag is None without saturation."""
    x = state.plant.x
    x_seen = stresses.measured(x, stress, w, scenario)
    controller, commanded, ci = CONTROLLERS[scenario.controller].step(
        params, stress, scenario, state.controller, x_seen, state.k
    )
    u, clipped = stresses.actuated(commanded, stress, scenario)
    plant = plant_step(stresses.plant_at(params, stress, scenario, state.k), state.plant, u)
    info = StepInfo(x=x, u=u, eta=ci.eta, eta_hat=ci.eta_hat, theta_hat=ci.theta_hat, V=ci.V, projected=ci.projected)
    return LoopState(k=state.k + 1, controller=controller, plant=plant), info, clipped


def _noise(stress, scenario: Scenario, n_steps: int):
    """The scan's per-step input: the draw's standard normals with noise, else nothing."""
    return stresses.standard_normals(stress.noise_key, n_steps) if scenario.noise else None


def rollout(
    params: DrawParams,
    start: Start,
    stress: StressParams | None,
    *,
    n_steps: int,
    history_length: int,
    scenario: Scenario,
    fields: tuple[str, ...] = StepInfo._fields,
) -> StepInfo:
    """Run ``n_steps`` closed-loop steps of one draw; every ``StepInfo`` field gains a leading step axis.

    Only ``fields`` are stored (the others are None): a trajectory the caller does not read is neither
    written nor, where nothing else needs it, computed."""
    init = initial_state(params, start, stress, scenario, history_length)

    def body(state, w):
        state, info, _ = step(params, stress, scenario, state, w)
        kept = (value if name in fields else None for name, value in zip(StepInfo._fields, info, strict=True))
        return state, StepInfo(*kept)

    _, info = jax.lax.scan(
        body,
        init,
        _noise(stress, scenario, n_steps),
        length=n_steps,
    )
    return info


def rollout_metrics(
    params: DrawParams,
    start: Start,
    stress: StressParams | None,
    *,
    n_steps: int,
    history_length: int,
    settings: accumulate.MetricSettings,
    scenario: Scenario,
    checkpoint: bool = False,
) -> dict[str, jax.Array]:
    """Run one draw for ``n_steps`` steps and return its metrics (``jaxdelay.loop.accumulate``), keeping no
    trajectory.

    ``checkpoint`` wraps the scan body in ``jax.checkpoint``: reverse-mode differentiation then stores only
    the carry of each step and recomputes the step's intermediates on the way back, so the memory of a
    gradient grows with the horizon by one carry per step (the worst-case search, ``jaxdelay.falsify.worst``).
    The equations are the same; XLA fuses the recomputed step its own way, which moves values in the last
    bits (4e-15 relative measured in tests/test_worst.py). The sweep never sets it."""
    init = initial_state(params, start, stress, scenario, history_length)
    x0 = start.x0
    threshold = accumulate.settle_threshold(x0, settings)
    rate_start = accumulate.rate_window_start(n_steps)

    def body(carry, w):
        loop, acc = carry
        advanced, info, clipped = step(params, stress, scenario, loop, w)
        acc = accumulate.update(acc, info, loop.k, threshold, params, settings, clipped, rate_start)
        return (advanced, acc), None

    if checkpoint:
        # prevent_cse=False: the scan already keeps XLA from merging the recomputation with the forward pass.
        body = jax.checkpoint(body, prevent_cse=False)
    (_, acc), _ = jax.lax.scan(
        body,
        (init, accumulate.init(x0, scenario, params.theta_true, settings)),
        _noise(stress, scenario, n_steps),
        length=n_steps,
    )
    return accumulate.finish(acc, x0, n_steps, params, scenario, threshold, history_length)


def batch_metrics(
    params,
    start,
    stress,
    *,
    n_steps: int,
    history_length: int,
    settings: accumulate.MetricSettings,
    scenario: Scenario,
    checkpoint: bool = False,
):
    """``rollout_metrics`` over a leading draw axis (not jitted: the sweep engine jits and shards it), in blocks of
    ``batching.block_size(n)`` draws."""
    return batched(
        partial(
            rollout_metrics,
            n_steps=n_steps,
            history_length=history_length,
            settings=settings,
            scenario=scenario,
            checkpoint=checkpoint,
        ),
        block_size(params.mask.shape[-1]),
    )(params, start, stress)


def batch_rollout(
    params,
    start,
    stress,
    *,
    n_steps: int,
    history_length: int,
    scenario: Scenario,
    fields: tuple[str, ...] = StepInfo._fields,
) -> StepInfo:
    """``rollout`` over a leading draw axis, in blocks of ``batching.block_size(n)`` draws (not jitted:
    ``rollout_batch`` jits it, ``jaxdelay.loop.simulate`` shards it); outputs ``(draws, steps, ...)``."""
    return batched(
        partial(rollout, n_steps=n_steps, history_length=history_length, scenario=scenario, fields=fields),
        block_size(params.mask.shape[-1]),
    )(params, start, stress)


#: ``batch_rollout`` compiled once per shape and scenario.
rollout_batch = jax.jit(batch_rollout, static_argnames=("n_steps", "history_length", "scenario", "fields"))
