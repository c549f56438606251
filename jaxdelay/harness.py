"""The closed loop with a selectable controller and real-world stresses (issue 8), in the kernel's layout.

One step k: the controller (``controllers``) sees ``x_seen = x_k + noise_std w_k``, commands ``u_k``; the
actuator applies ``clip(u_k, -u_max, u_max)``; the plant (5) moves with its step-k parameters: ``phi,
gamma1, gamma2`` re-sampled by ZOH from ``a(t_k) = a + drift t_k`` (``t_k = k T``, exact ZOH each step,
``plant.zoh``; the delay d is held), and the delay ``d`` before step ``delay_change_step``, ``d_after``
from it on. Metrics (``scan_metrics``) measure the true ``x_k`` and the applied ``u_k``.

Which controller and which stresses are *static* (``Scenario``, a hashable NamedTuple): each combination
traces its own kernel, and a stress that is off is not in the compiled code at all. Per draw the stress
values are arrays (``ScenarioParams``), and a draw whose value means "off" (``noise_std = 0``,
``u_max = inf``, ``drift = 0``, ``d_after = d``) runs bitwise as the unstressed loop: the stressed value is
selected with ``where``, never computed into the unstressed one. ``Scenario()`` (the paper's regulator,
no stress) is the same arithmetic as ``kernel.step`` (tests/test_stresses.py checks it bitwise).

Noise: ``w_k`` is standard normal from ``fold_in(noise_key, k)``, ``noise_key = fold_in(draw_key,
QUANTITY_ID["noise_stream"])`` in a sweep: a draw's noise depends on its key and step only, so it is the
same whatever the chunk, device or horizon.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxdelay import _validate, kernel, scan_metrics
from jaxdelay.controllers import CONTROLLERS
from jaxdelay.plant import zoh
from jaxdelay.simulation import Trajectory, build_draws, check_plant

#: A step index no run reaches: ``delay_change_step`` when the delay never changes.
NEVER = 2**62


class Scenario(NamedTuple):
    """The static choices of a run: the controller's name and which stresses are compiled in."""

    controller: str = "paper"
    noise: bool = False
    saturation: bool = False
    drift: bool = False
    delay_change: bool = False


class ScenarioParams(NamedTuple):
    """Per-draw stress settings and ``d_hat`` (a pytree of arrays; a leading draw axis for a batch)."""

    d_hat: jax.Array  # shape=(), int: the delay fixed_delay_rls assumes
    noise_std: jax.Array  # shape=(), float >= 0
    noise_key: jax.Array  # shape=(2,), uint32: raw threefry key of the draw's noise stream
    u_max: jax.Array  # shape=(), float > 0 (inf: no saturation)
    drift: jax.Array  # shape=(), float: da/dt
    a: jax.Array  # shape=(), float: continuous plant (4), read only with drift
    b: jax.Array  # shape=()
    tau: jax.Array  # shape=()
    T: jax.Array  # shape=()
    change_step: jax.Array  # shape=(), int: first step with the new delay (NEVER: no change)
    d_after: jax.Array  # shape=(), int


def standard_normals(noise_key, n_steps: int):
    """``w_k``, k < n_steps, of one draw's stream (``noise_key`` shape ``(2,)``) or batch-last ``(2, B)``."""

    def one(key_data):
        key = jax.random.wrap_key_data(key_data)
        return jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(key, k), (), jnp.float64))(jnp.arange(n_steps))

    return one(noise_key) if noise_key.ndim == 1 else jax.vmap(one, in_axes=1, out_axes=1)(noise_key)


def _plant_at(params: kernel.DrawParams, sp: ScenarioParams, scenario: Scenario, k) -> kernel.DrawParams:
    """The plant (5) that moves x_k to x_{k+1}: drifted ZOH gains, the changed delay."""
    if scenario.drift:
        sampled = zoh(sp.a + sp.drift * (k * sp.T), sp.b, sp.tau, sp.T)
        moving = sp.drift != 0
        params = params._replace(
            phi=jnp.where(moving, sampled.phi, params.phi),
            gamma1=jnp.where(moving, sampled.gamma1, params.gamma1),
            gamma2=jnp.where(moving, sampled.gamma2, params.gamma2),
        )
    if scenario.delay_change:
        params = params._replace(d=jnp.where(k >= sp.change_step, sp.d_after, params.d))
    return params


def step(scenario: Scenario, params, sp, state: kernel.LoopState, w):
    """One closed-loop step: ``(next state, StepInfo, whether the actuator clipped u_k)``.

    ``state.regulator`` holds the controller's state; ``w`` is this step's standard normal (unused
    without noise)."""
    controller = CONTROLLERS[scenario.controller]
    x = state.plant.x
    x_seen = jnp.where(sp.noise_std > 0, x + sp.noise_std * w, x) if scenario.noise else x
    ctrl, commanded, ci = controller.step(params, sp, state.regulator, x_seen, state.k)
    u = jnp.clip(commanded, -sp.u_max, sp.u_max) if scenario.saturation else commanded
    plant = kernel.plant_step(_plant_at(params, sp, scenario, state.k), state.plant, u)
    info = kernel.StepInfo(x=x, u=u, eta=ci.eta, eta_hat=ci.eta_hat, theta_hat=ci.theta_hat, V=ci.V,
                           projected=ci.projected)
    return kernel.LoopState(k=state.k + 1, regulator=ctrl, plant=plant), info, u != commanded


def _start(scenario: Scenario, params, start, sp, n_steps: int, history_length: int):
    """The initial loop state (controller state in ``regulator``) and the scan's inputs (noise or None)."""
    memory = max(history_length, params.mask.shape[0])
    init = kernel.initial_state(params, start, history_length)
    ctrl = CONTROLLERS[scenario.controller].init(params, start, sp, memory)
    noise = standard_normals(sp.noise_key, n_steps) if scenario.noise else None
    return init._replace(regulator=ctrl), noise


def rollout(params, start, sp, *, n_steps: int, history_length: int, scenario: Scenario) -> kernel.StepInfo:
    """``kernel.rollout`` with ``scenario``'s controller and stresses; outputs gain a leading step axis."""
    init, noise = _start(scenario, params, start, sp, n_steps, history_length)
    _, info = jax.lax.scan(lambda s, w: step(scenario, params, sp, s, w)[:2], init, noise, length=n_steps)
    return info


def rollout_metrics(params, start, sp, *, n_steps: int, history_length: int, settings: scan_metrics.MetricSettings,
                    scenario: Scenario) -> dict[str, jax.Array]:
    """``scan_metrics.rollout_metrics`` for ``scenario``. Extra column with saturation: ``n_saturated``
    (steps before divergence where the actuator clipped). For controllers other than ``paper`` V (24)
    is undefined: ``n_lyapunov_increase = -1``, ``max_lyapunov_increase = 0``."""
    init, noise = _start(scenario, params, start, sp, n_steps, history_length)
    x0 = start.x0
    threshold = jnp.where(x0 != 0, settings.settle_tol * jnp.abs(x0), settings.settle_tol)

    def body(carry, w):
        loop, acc, saturated = carry
        advanced, info, clipped = step(scenario, params, sp, loop, w)
        acc = scan_metrics._observe(acc, info, loop.k, threshold, params, settings)
        return (advanced, acc, saturated + (acc.alive & clipped)), None

    zero = jnp.zeros(x0.shape, jnp.int64)
    (_, acc, saturated), _ = jax.lax.scan(body, (init, scan_metrics._start(x0), zero), noise, length=n_steps)
    out = scan_metrics._finish(acc, x0, n_steps, params)
    if scenario.controller != "paper":
        out["n_lyapunov_increase"] = zero - 1
        out["max_lyapunov_increase"] = jnp.zeros_like(x0)
    if scenario.saturation:
        out["n_saturated"] = saturated
    return out


def batch_metrics(params, start, sp, *, n_steps: int, history_length: int, settings, scenario: Scenario):
    """``rollout_metrics`` over a leading draw axis (not jitted: the sweep jits and shards it)."""
    return kernel.batched(partial(rollout_metrics, n_steps=n_steps, history_length=history_length,
                                  settings=settings, scenario=scenario))(params, start, sp)


@partial(jax.jit, static_argnames=("n_steps", "history_length", "scenario"))
def rollout_batch(params, start, sp, *, n_steps: int, history_length: int, scenario: Scenario) -> kernel.StepInfo:
    """``rollout`` over a leading draw axis, compiled once per shape and scenario; ``(draws, steps, ...)``."""
    return kernel.batched(partial(rollout, n_steps=n_steps, history_length=history_length, scenario=scenario))(
        params, start, sp)


# --- host side -----------------------------------------------------------------------------------------


def noise_keys(seed: int, draw_key_id: int, indices) -> np.ndarray:
    """Raw noise keys ``fold_in(fold_in(key(seed), i), draw_key_id)`` of draws ``indices``: ``(len, 2)`` uint32."""
    base = jax.random.key(seed)
    fold = jax.vmap(lambda i: jax.random.key_data(jax.random.fold_in(jax.random.fold_in(base, i), draw_key_id)))
    return np.asarray(fold(jnp.asarray(indices, jnp.int64)))


def scenario_params(n_draws: int, **values) -> ScenarioParams:
    """Per-draw ``ScenarioParams`` (batch-first numpy) from scalars or arrays; absent fields mean "off"."""
    defaults = dict(d_hat=0, noise_std=0.0, noise_key=np.zeros(2, np.uint32), u_max=np.inf, drift=0.0, a=0.0,
                    b=0.0, tau=0.0, T=1.0, change_step=NEVER, d_after=0)
    out = {}
    for name, default in defaults.items():
        value = values.pop(name, None)
        value = default if value is None else value
        dtype = np.uint32 if name == "noise_key" else (np.int64 if name in ("d_hat", "change_step", "d_after") else np.float64)
        shape = (n_draws, 2) if name == "noise_key" else (n_draws,)
        out[name] = np.ascontiguousarray(np.broadcast_to(np.asarray(value, dtype), shape))
    if values:
        raise ValueError(f"unknown scenario fields {sorted(values)}")
    return ScenarioParams(**out)


def assumption_broken(columns: dict, metric_columns: dict, n_steps: int) -> np.ndarray:
    """Whether a draw leaves the paper's assumptions (documented rule, README "Stresses"):

    ``d > p`` at any step (the initial delay, or ``d_after`` when the change happens within the horizon;
    Assumption 1), a delay that changes within the horizon (the plant (4) has a constant delay),
    ``phi < phi_min`` (Assumption 2), ``gamma1 + gamma2 < gamma_min`` (Assumption 3), ``noise_std > 0``
    (the regulator sees x exactly), ``drift != 0`` (constant a), or a saturated input at some step
    (``n_saturated > 0``: the plant gets the commanded u).
    """
    c = columns
    broken = (c["d"] > c["p"]) | (c["phi"] < c["phi_min"]) | (c["gamma1"] + c["gamma2"] < c["gamma_min"])
    if "delay_change_step" in c:
        changes = (c["delay_change_step"] < n_steps) & (c["d_after"] != c["d"])
        broken |= changes | ((c["delay_change_step"] < n_steps) & (c["d_after"] > c["p"]))
    if "noise_std" in c:
        broken |= c["noise_std"] > 0
    if "drift" in c:
        broken |= c["drift"] != 0
    if "n_saturated" in metric_columns:
        broken |= metric_columns["n_saturated"] > 0
    return np.asarray(broken, bool)


def simulate(plant, config, x0, n_steps: int, *, controller: str = "paper", d_hat=None, noise_std=0.0,
             noise_seed: int = 0, u_max=np.inf, drift=0.0, continuous=None, delay_change_step=None,
             d_after=None) -> Trajectory:
    """``jaxdelay.simulate`` with a controller (``controllers.CONTROLLERS``) and stresses.

    ``d_hat`` (fixed_delay_rls only; default each draw's ``p``) is whole, in ``[0, p]``. ``noise_std >= 0``
    (draw ``j``'s stream is ``fold_in(key(noise_seed), j)``), ``u_max > 0`` (``inf``: off), ``drift`` (da/dt;
    needs ``continuous = (a, b, tau, T)``, the plant (4) that ``plant`` samples), ``delay_change_step`` and
    ``d_after`` (together). Each is a scalar or one value per draw. A stress is compiled in only when
    given. Raises ``ValueError`` naming the argument before anything is computed.
    """
    _validate.choice("controller", controller, CONTROLLERS)
    steps = _validate.non_negative_int("n_steps", n_steps)
    if steps.ndim != 0 or int(steps) < 1:
        raise ValueError(f"n_steps must be a whole number >= 1, got {n_steps!r}")
    values, flags = {}, {}
    if (delay_change_step is None) != (d_after is None):
        raise ValueError("delay_change_step and d_after must be given together")
    if delay_change_step is not None:
        values["change_step"] = _validate.non_negative_int("delay_change_step", delay_change_step)
        values["d_after"] = _validate.non_negative_int("d_after", d_after)
        flags["delay_change"] = True
    if np.any(np.asarray(noise_std) != 0):
        values["noise_std"] = _validate.non_negative("noise_std", noise_std)
        flags["noise"] = True
    if np.any(np.asarray(u_max) != np.inf):
        u = np.asarray(u_max, np.float64)
        if np.any(~(u > 0)):
            raise ValueError(f"u_max must be > 0 (inf: no saturation), got {u_max!r}")
        values["u_max"] = u
        flags["saturation"] = True
    if np.any(np.asarray(drift) != 0):
        if continuous is None:
            raise ValueError("drift needs continuous = (a, b, tau, T), the plant (4) sampled to plant")
        values.update(zip(("a", "b", "tau", "T"), (_validate.as_float_array(n, v) for n, v in
                                                     zip(("a", "b", "tau", "T"), continuous))))
        values["drift"] = _validate.as_float_array("drift", drift)
        flags["drift"] = True
    fields = check_plant(plant)
    history = int(np.max(fields["d"])) + 2
    if "d_after" in values:
        history = max(history, int(np.max(values["d_after"])) + 2)
    params, start, history_length, batch = build_draws(plant, config, x0, history_length=history)
    n_draws = params.phi.shape[0]
    p = np.broadcast_to(config.p, (n_draws,))
    if controller == "fixed_delay_rls":
        dh = p if d_hat is None else _validate.non_negative_int("d_hat", d_hat)
        if np.any(dh > p):
            raise ValueError(f"d_hat must be in [0, p] (the model must fit theta's p + 3 entries), got {d_hat!r}")
        values["d_hat"] = dh
    elif d_hat is not None:
        raise ValueError("d_hat applies to controller='fixed_delay_rls' only")
    if flags.get("noise"):
        values["noise_key"] = np.asarray(jax.vmap(lambda j: jax.random.key_data(
            jax.random.fold_in(jax.random.key(noise_seed), j)))(jnp.arange(n_draws)))
    sp = scenario_params(n_draws, **values)
    scenario = Scenario(controller=controller, **flags)
    with np.errstate(all="ignore"):
        info = jax.device_get(rollout_batch(params, start, sp, n_steps=int(steps), history_length=history_length,
                                            scenario=scenario))
    if batch is None:
        info = jax.tree.map(lambda a: a[0], info)
    return Trajectory(**info._asdict())
