"""The closed loop as one pure ``jax.lax.scan`` kernel: one step of controller, stresses and plant, rolled out.

One step k (``step``): the controller (any ``jaxdelay.protocol.Controller``, the built-ins of
``jaxdelay.loop.controllers`` among them) sees ``x_k`` (plus noise) and its past commands, commands ``u_k``;
the actuator applies it (clipped, with saturation); the plant (5) moves to ``x_{k+1}`` with its step-k
parameters (drift, a delay change), the input the actuator holds (jitter, a delay ramp) and a disturbance; a
higher-order plant (``DrawParams.plant``) moves its state by the vector form of (5) instead
(``state_space_step``), and the controller sees its output. ``rollout`` scans it and returns every step's
``StepInfo``; ``rollout_metrics`` folds each step into the per-draw accumulator (``jaxdelay.loop.accumulate``)
and keeps no trajectory. Both are written for one draw and run on batches through ``jaxdelay.loop.batching``.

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
from jaxdelay.loop.state import DrawParams, LoopState, PlantState, Start, StepInfo, StressParams
from jaxdelay.options import Scenario
from jaxdelay.protocol import Controller, Known, Report, Truth

__all__ = [
    "batch_metrics",
    "batch_rollout",
    "initial_state",
    "known",
    "plant_step",
    "rollout",
    "rollout_batch",
    "rollout_metrics",
    "state_space_step",
    "step",
]


def known(params: DrawParams, stress: StressParams | None, scenario: Scenario, start: Start | None = None) -> Known:
    """What the scenario's controller is told about a draw (``jaxdelay.protocol.Known``): never the true plant,
    except an oracle's ``truth``. The initial values (``theta0``, ``P0`` and its inverse and factors) come with
    ``start``, for ``init``; ``step`` is told the rest."""
    controller = scenario.control
    return Known(
        mask=params.mask,
        phi_min=params.phi_min,
        gamma_min=params.gamma_min,
        k0=params.k0,
        theta0=None if start is None else start.theta0,
        P0=None if start is None else start.P0,
        P0_inv=start.P0_inv if start is not None and scenario.records_lyapunov else None,
        P0_factors=() if start is None else start.factors0,
        T=stress.T if "T" in controller.told else None,
        d_hat=stress.d_hat if "d_hat" in controller.told else None,
        truth=_truth(params) if controller.oracle else None,
    )


def _per_draw(function, ndim: int):
    """``function`` mapped over ``ndim`` trailing batch axes of every argument and result (a controller written
    for one draw, on the kernel's batch-last blocks)."""
    for _ in range(ndim):
        function = jax.vmap(function, in_axes=-1, out_axes=-1)
    return function


def _init(controller: Controller, known_: Known, options, ndim: int):
    if controller.batch_last:
        return controller.init(known_, options)
    return _per_draw(lambda kn: controller.init(kn, options), ndim)(known_)


def _step(controller: Controller, known_: Known, options, state, x, k, u_past):
    if controller.batch_last:
        return controller.step(known_, options, state, x, k, u_past)

    def one(kn, st, xi, past):
        new, u, report = controller.step(kn, options, st, xi, k, past)
        u = jnp.asarray(u)
        if u.shape != () or not jnp.issubdtype(u.dtype, jnp.floating):
            raise ValueError(
                f"controller {controller.name!r}: step must return u_k as a float scalar, got {u.shape} {u.dtype}"
            )
        return new, u.astype(xi.dtype), report

    return _per_draw(one, jnp.ndim(x))(known_, state, x, u_past)


def _filled(controller: Controller, report, x, theta_true):
    """The step's ``Report`` with its None fields filled in (``jaxdelay.protocol``): eta and eta_hat with x,
    projected with False, and an absent estimate with the true theta (its metrics then read "undefined")."""
    if not isinstance(report, Report):
        raise ValueError(f"controller {controller.name!r}: step must return (state, u, jaxdelay.Report)")
    if controller.estimate != (report.theta_hat is not None):
        raise ValueError(
            f"controller {controller.name!r}: estimate={controller.estimate} but its Report.theta_hat is "
            f"{'None' if report.theta_hat is None else 'given'}"
        )
    return Report(
        theta_hat=theta_true if report.theta_hat is None else report.theta_hat,
        projected=jnp.zeros(jnp.shape(x), bool) if report.projected is None else report.projected,
        eta=x if report.eta is None else report.eta,
        eta_hat=x if report.eta_hat is None else report.eta_hat,
    )


def initial_state(
    params: DrawParams, start: Start, stress: StressParams | None, scenario: Scenario, history_length: int
) -> LoopState:
    """The state before step 0: the controller's initial state, a plant at ``x0`` with zero input history."""
    x0 = jnp.asarray(start.x0, dtype=start.theta0.dtype)
    controller = scenario.control
    state = _init(controller, known(params, stress, scenario, start), scenario.bound_options, x0.ndim)
    history = jnp.zeros((history_length, *x0.shape), dtype=x0.dtype)
    plant = PlantState(x=x0, u_history=history, z=None if params.plant is None else _state_at(params.plant.c, x0))
    commanded = None
    if controller.past_inputs:
        memory = max(history_length, params.mask.shape[0])  # every past input it may need: >= d_max + 2, >= n
        commanded = jnp.zeros((memory, *x0.shape), dtype=x0.dtype)
    # k is the same for every draw of a batch: one scalar, not one per draw.
    return LoopState(k=jnp.zeros((), dtype=jnp.int64), controller=state, plant=plant, commanded=commanded)


def plant_step(params: DrawParams, plant: PlantState, u, lags=None) -> PlantState:
    """The plant (5): ``x_{k+1} = phi x_k + gamma1 u_{k-d} + gamma2 u_{k-d-1}``.

    ``lags``: the indices in ``[u_k, u_{k-1}, ...]`` of the inputs gamma1 and gamma2 multiply, ``(d, d + 1)``
    unless the packet delays vary (``jaxdelay.loop.stresses.packet_lags``: the held inputs ``v_k, v_{k-1}``)."""
    history = jnp.concatenate([u[None], plant.u_history[:-1]])  # [u_k, u_{k-1}, ...]
    first, second = (params.d, params.d + 1) if lags is None else lags
    x_next = params.phi * plant.x + params.gamma1 * gather(history, first) + params.gamma2 * gather(history, second)
    return PlantState(x=x_next, u_history=history)


def _state_at(c, y0):
    """The least-norm state with output ``c' z = y0``: for ``jaxdelay.model.plant.cascade`` (``c = e_1``) the plant
    at ``x = y0`` with its extra dynamics at rest."""
    return c * (y0 / jnp.sum(c * c, axis=0))


def state_space_step(params: DrawParams, plant: PlantState, u) -> PlantState:
    """A higher-order plant, the vector form of (5): ``z_{k+1} = Phi z_k + gamma1 u_{k-d} + gamma2 u_{k-d-1}``,
    measured as ``y_{k+1} = c' z_{k+1}`` (``jaxdelay.model.plant.SampledStateSpace``); axis 0 of ``z`` is the
    state, any draw axes trail."""
    sampled = params.plant
    history = jnp.concatenate([u[None], plant.u_history[:-1]])  # [u_k, u_{k-1}, ...]
    z_next = (
        jnp.sum(sampled.Phi * plant.z[None], axis=1)
        + sampled.gamma1 * gather(history, params.d)
        + sampled.gamma2 * gather(history, params.d + 1)
    )
    return PlantState(x=jnp.sum(sampled.c * z_next, axis=0), u_history=history, z=z_next)


def step(params: DrawParams, stress: StressParams | None, scenario: Scenario, state: LoopState, w, lags=None, e=None):
    """One closed-loop step k: ``(state_{k+1}, StepInfo_k, whether the actuator clipped u_k)``.

    ``w`` is this step's standard normal (read only with noise), ``lags`` the history indices of the held inputs
    (with jitter or a delay ramp), ``e`` the disturbance ``e_k`` (with one); the clip flag is None without
    saturation."""
    x = state.plant.x
    x_seen = stresses.measured(x, stress, w, scenario)
    controller = scenario.control
    told = known(params, stress, scenario)
    new, commanded, report = _step(
        controller, told, scenario.bound_options, state.controller, x_seen, state.k, state.commanded
    )
    report = _filled(controller, report, x_seen, params.theta_true)
    if scenario.records_lyapunov:
        lyapunov = controller.lyapunov if controller.batch_last else _per_draw(controller.lyapunov, jnp.ndim(x))
        V = lyapunov(told, _truth(params), new)
    else:
        V = jnp.zeros_like(x)
    u, clipped = stresses.actuated(commanded, stress, scenario)
    moving = stresses.plant_at(params, stress, scenario, state.k)
    if params.plant is None:
        plant = plant_step(moving, state.plant, u, lags)
        plant = plant._replace(x=stresses.disturbed(plant.x, moving, stress, e, scenario))
    else:
        # The plant model is static: a higher-order plant's matrices are part of the inputs' structure, and the
        # paper's plant (4) compiles without them. Jitter, a ramp and a disturbance are refused with it (spec).
        plant = state_space_step(moving, state.plant, u)
    info = StepInfo(
        x=x, u=u, eta=report.eta, eta_hat=report.eta_hat, theta_hat=report.theta_hat, V=V, projected=report.projected
    )
    past = None if state.commanded is None else jnp.concatenate([commanded[None], state.commanded[:-1]])
    return LoopState(k=state.k + 1, controller=new, plant=plant, commanded=past), info, clipped


def _truth(params: DrawParams) -> Truth:
    return Truth(params.phi, params.gamma1, params.gamma2, params.d, params.theta_true, params.representable)


def _per_step(stress, scenario: Scenario, n_steps: int, history_length: int):
    """The scan's per-step inputs ``(w, lags, e)``, each None where its stress is absent: the draw's standard
    normals (noise), the held inputs' history indices (jitter, a delay ramp), the disturbance."""
    w = stresses.standard_normals(stress.noise_key, n_steps) if scenario.noise else None
    lags = None
    if scenario.jitter or scenario.delay_ramp:
        lags = stresses.packet_lags(stresses.packet_delays(stress, scenario, n_steps), history_length)
    e = stresses.disturbance(stress, n_steps) if scenario.disturbance else None
    return w, lags, e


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

    def body(state, xs):
        state, info, _ = step(params, stress, scenario, state, *xs)
        kept = (value if name in fields else None for name, value in zip(StepInfo._fields, info, strict=True))
        return state, StepInfo(*kept)

    _, info = jax.lax.scan(
        body,
        init,
        _per_step(stress, scenario, n_steps, history_length),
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
    residual_start = accumulate.residual_window_start(n_steps)

    def body(carry, xs):
        loop, acc = carry
        advanced, info, clipped = step(params, stress, scenario, loop, *xs)
        acc = accumulate.update(acc, info, loop.k, threshold, params, settings, clipped, rate_start, residual_start)
        return (advanced, acc), None

    if checkpoint:
        # prevent_cse=False: the scan already keeps XLA from merging the recomputation with the forward pass.
        body = jax.checkpoint(body, prevent_cse=False)
    (_, acc), _ = jax.lax.scan(
        body,
        (init, accumulate.init(x0, scenario, params.theta_true, settings)),
        _per_step(stress, scenario, n_steps, history_length),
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
