"""``simulate``: one plant or a batch of plants in the closed loop, full trajectories returned.

One function for every controller and stress: the controller (``jaxdelay.options.CONTROLLERS``), the
regulator's options (``config.projection``, ``config.rls``) and the stresses given compose freely, except
where a combination has no meaning (``jaxdelay.options.Scenario``).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

from jaxdelay import _validate
from jaxdelay.loop import kernel
from jaxdelay.loop.batching import BLOCK
from jaxdelay.loop.inputs import build_draws, check_plant
from jaxdelay.loop.state import StepInfo
from jaxdelay.loop.stresses import stress_params
from jaxdelay.model.config import RegulatorConfig
from jaxdelay.model.plant import DiscretePlant
from jaxdelay.options import Scenario
from jaxdelay.protocol import Controller, register_controller, resolve_controller

__all__ = ["FIELDS", "Trajectory", "simulate"]

#: The trajectory fields ``simulate`` can return (``fields``), the kernel's ``StepInfo``.
FIELDS = StepInfo._fields


class Trajectory(StepInfo):
    """A closed-loop run, every array indexed by step ``k = 0 .. n_steps-1`` (after a draw axis in a batch).

    The fields of the kernel's ``StepInfo``, as numpy arrays:

    Attributes:
        x: the plant's state ``x_k``; ``x[..., 0]`` is ``x0``.
        u: input ``u_k`` applied at step k (15) (after saturation, if any).
        eta: ``eta_k`` of (8) (``eta_0 = x0``: the input history starts at zero); the predicted state
            ``z_k`` for the oracle and fixed_delay_rls.
        eta_hat: ``eta_hat_k`` of (9) (``z_k`` for the others).
        theta_hat: estimate ``theta_hat_k`` of (17) after L, shape ``(..., n_steps, p + 3)``; in a batch with
            several ``p`` it is padded to ``p_max + 3`` with zeros.
        V: Lyapunov function (24) from the true theta; NaN for a draw whose plant is not of the form
            (6) for its ``p`` (``d > p``); 0 for controllers other than the paper's.
        projected: whether L (or another controller's guard) changed the RLS estimate at step k.

    A field left out of ``simulate``'s ``fields`` is None.
    """

    __slots__ = ()


def _stream_keys(seed: int, n_draws: int) -> np.ndarray:
    """Draw ``j``'s raw key ``fold_in(key(seed), j)``, ``(n_draws, 2)``."""
    fold = jax.vmap(lambda j: jax.random.key_data(jax.random.fold_in(jax.random.key(seed), j)))
    return np.asarray(fold(jnp.arange(n_draws)))


def _packet_values(p, jitter, jitter_seed, delay_ramp, n_draws):
    """Checked jitter or delay-ramp values (``jaxdelay.loop.stresses``) and their flag."""
    if jitter is not None and delay_ramp is not None:
        raise ValueError("jitter and delay_ramp each set every packet's delay: give one")
    name, pair = ("jitter", jitter) if jitter is not None else ("delay_ramp", delay_ramp)
    if len(pair) != 2:
        raise ValueError(f"{name} must be a pair ({'lo, hi' if name == 'jitter' else 'from, to'}), got {pair!r}")
    first, second = (_validate.non_negative_int(name, v) for v in pair)
    if np.any(np.maximum(first, second) > p):
        raise ValueError(f"{name} must be whole packet delays in [0, p] (p = {p.tolist()}), got {pair!r}")
    if name == "delay_ramp":
        return {"ramp_from": first, "ramp_to": second}, {"delay_ramp": True}
    if np.any(first > second):
        raise ValueError(f"jitter = (lo, hi) must have lo <= hi, got {pair!r}")
    return {"jitter_lo": first, "jitter_hi": second, "jitter_key": _stream_keys(jitter_seed, n_draws)}, {"jitter": True}


def _disturbance_values(disturbance, disturbance_seed, disturbance_kind, T, n_draws):
    """Checked disturbance values ``(const, sine, freq, random)`` and the flag."""
    if len(disturbance) != 4:
        raise ValueError(f"disturbance must be (const, sine, freq, random), got {disturbance!r}")
    const, sine, freq, random = disturbance
    values = {"disturbance_const": _validate.as_float_array("disturbance const", const)}
    for name, v in (("sine", sine), ("freq", freq), ("random", random)):
        values[f"disturbance_{name}"] = _validate.non_negative(f"disturbance {name}", v)
    if np.any(values["disturbance_sine"] != 0) and T is None:
        raise ValueError("a sinusoidal disturbance sin(freq k T) needs T (seconds, > 0)")
    values["disturbance_key"] = _stream_keys(disturbance_seed, n_draws)
    values["disturbance_state"] = _validate.choice("disturbance_kind", disturbance_kind, ("input", "state")) == "state"
    return values, {"disturbance": True}


def _stress_values(
    n_draws, controller, d_hat, p, noise_std, noise_seed, u_max, drift, continuous, delay_change_step, d_after, T
):
    """Checked per-draw stress values and which stresses are on: ``(values, flags)``."""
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
        values["noise_key"] = np.asarray(
            jax.vmap(lambda j: jax.random.key_data(jax.random.fold_in(jax.random.key(noise_seed), j)))(
                jnp.arange(n_draws)
            )
        )
    if np.any(np.asarray(u_max) != np.inf):
        u = np.asarray(u_max, np.float64)
        if np.any(~(u > 0)):
            raise ValueError(f"u_max must be > 0 (inf: no saturation), got {u_max!r}")
        values["u_max"] = u
        flags["saturation"] = True
    if np.any(np.asarray(drift) != 0):
        if continuous is None:
            raise ValueError("drift needs continuous = (a, b, tau, T), the plant (4) sampled to plant")
        names = ("a", "b", "tau", "T")
        if len(continuous) != len(names):
            raise ValueError(f"continuous must be (a, b, tau, T), got {continuous!r}")
        values.update({name: _validate.as_float_array(name, v) for name, v in zip(names, continuous, strict=True)})
        values["drift"] = _validate.as_float_array("drift", drift)
        flags["drift"] = True
    if "d_hat" in controller.told:
        dh = p if d_hat is None else _validate.non_negative_int("d_hat", d_hat)
        if np.any(dh > p):
            raise ValueError(f"d_hat must be in [0, p] (the model must fit theta's p + 3 entries), got {d_hat!r}")
        values["d_hat"] = dh
    elif d_hat is not None:
        raise ValueError(
            f"d_hat applies to a controller told an assumed delay (fixed_delay_rls, adaptive_predictor), not "
            f"{controller.name!r}"
        )
    if T is not None:
        values["T"] = _validate.positive("T", T)
    elif "T" in controller.told:
        raise ValueError(f"controller {controller.name!r} is told the sampling period: pass T (seconds, > 0)")
    return values, flags


@functools.lru_cache(maxsize=32)
def _sharded_rollout(n_steps: int, history_length: int, scenario: Scenario, fields: tuple, devices: tuple):
    """``kernel.batch_rollout`` (blocks of ``batching.block_size(n)``) on each of ``devices``, the draws split
    evenly between them (``jax.shard_map``, no communication); one compiled program per static configuration."""
    per_device = functools.partial(
        kernel.batch_rollout, n_steps=n_steps, history_length=history_length, scenario=scenario, fields=fields
    )
    mesh = Mesh(np.array(devices), ("draws",))
    draws = PartitionSpec("draws")
    # No collectives, so the varying-across-devices check (which trips over the scan's constant carry) is off.
    return jax.jit(jax.shard_map(per_device, mesh=mesh, in_specs=draws, out_specs=draws, check_vma=False))


def _fields(fields) -> tuple[str, ...]:
    if fields is None:
        return FIELDS
    chosen = (fields,) if isinstance(fields, str) else tuple(fields)
    unknown = [f for f in chosen if f not in FIELDS]
    if not chosen or unknown or len(set(chosen)) != len(chosen):
        raise ValueError(f"fields must be distinct names out of {', '.join(FIELDS)}, got {fields!r}")
    return tuple(f for f in FIELDS if f in chosen)


def _devices(devices, n_draws: int) -> tuple:
    """The devices a batch runs on: the first ``devices`` of JAX's (default all), no more than it has blocks."""
    available = jax.local_devices()
    if devices is None:
        count = len(available)
    else:
        count = _validate.non_negative_int("devices", devices)
        if count.ndim != 0 or not 1 <= int(count) <= len(available):
            raise ValueError(
                f"devices must be a whole number in [1, {len(available)}] (JAX's local devices), got {devices!r}"
            )
    return tuple(available[: max(1, min(int(count), -(-n_draws // BLOCK)))])


def _run(params, start, stress, n_steps, history_length, scenario, fields, devices):
    """The batch on ``devices``: padded with copies of its last draw to a multiple of their count, cut back after.
    A draw's result depends neither on its lane nor on its block (tests/test_kernel.py), so not on the split."""
    n_draws = params.phi.shape[0]
    padding = -n_draws % len(devices)
    args = (params, start, stress)
    if padding:
        args = jax.tree.map(lambda leaf: np.concatenate([leaf, np.repeat(leaf[-1:], padding, axis=0)]), args)
    run = _sharded_rollout(n_steps, history_length, scenario, fields, devices)
    return jax.tree.map(lambda leaf: leaf[:n_draws], jax.device_get(run(*args)))


def simulate(
    plant: DiscretePlant,
    config: RegulatorConfig,
    x0,
    n_steps: int,
    *,
    controller="paper",
    controller_options=None,
    d_hat=None,
    T=None,
    noise_std=0.0,
    noise_seed: int = 0,
    u_max=np.inf,
    drift=0.0,
    continuous=None,
    delay_change_step=None,
    d_after=None,
    jitter=None,
    jitter_seed: int = 0,
    delay_ramp=None,
    disturbance=None,
    disturbance_seed: int = 0,
    disturbance_kind="input",
    fields=None,
    devices=None,
) -> Trajectory:
    """Run a plant (or a batch of plants) in the closed loop for ``n_steps`` steps.

    Args:
        plant: the sampled plant (5), from ``discretize`` or given directly. Its ``d`` may exceed
            ``config.p``: the run then shows a plant the regulator's model cannot describe.
        config: regulator settings; its ``projection`` and ``rls`` choose the kernel.
        x0: initial state, finite.
        n_steps: horizon, a whole number ``>= 1``.
        controller: a ``jaxdelay.Controller`` or a name ``jaxdelay.resolve_controller`` resolves: a built-in
            (``"paper"``, ``"oracle"``, ``"fixed_delay_rls"``, ``"multi_model"``, ``"adaptive_predictor"``,
            ``"switching"``), a registered name or ``"module:attribute"``. A ``Controller`` object is registered
            under its name.
        controller_options: the controller's own options (a mapping; its defaults otherwise).
        d_hat: the delay a controller told ``d_hat`` assumes (``fixed_delay_rls``, ``adaptive_predictor``), whole,
            in ``[0, p]`` (default each draw's ``p``).
        T: the sampling period in seconds, for a controller told ``T`` (required then).
        noise_std: measurement noise ``>= 0``; draw ``j``'s stream is ``fold_in(key(noise_seed), j)``.
        u_max: actuator limit ``> 0`` (``inf``: none).
        drift: ``da/dt`` of the plant (4); needs ``continuous = (a, b, tau, T)``, the plant that ``plant``
            samples.
        delay_change_step, d_after: from step ``delay_change_step`` on the plant delay is ``d_after``
            (give both).
        jitter: ``(lo, hi)``, whole, ``0 <= lo <= hi <= p``: each command's packet delay is uniform on
            ``lo .. hi`` per step, draw ``j``'s stream ``fold_in(key(jitter_seed), j)``; the actuator holds the
            newest packet received (``jaxdelay.loop.stresses``).
        delay_ramp: ``(from, to)``, whole, in ``[0, p]``: the packet delay moves in a straight line from
            ``from`` at step 0 to ``to`` at the last step. Neither with a delay change, nor with each other.
        disturbance: ``(const, sine, freq, random)``: ``e_k = const + sine sin(freq k T) + random r_k``, ``r_k``
            uniform on ``[-1, 1)`` from ``fold_in(key(disturbance_seed), j)``; ``disturbance_kind`` ``"input"``
            (through ``gamma1 + gamma2``) or ``"state"``.
        fields: the trajectory fields to return (``FIELDS``; default all); the others are None and are
            not stored. Without ``"V"`` the regulator does not carry ``P_k^-1`` (V (24) is its only use).
        devices: how many of JAX's local devices to split the batch over (default all; a CPU is split
            into devices by ``jaxdelay.use_cpu_devices``). Results do not depend on it, bit for bit.

    Each stress value is a scalar or one value per draw; a stress is compiled in only when given.

    Returns:
        A ``Trajectory`` of numpy arrays of shape ``(n_steps,)`` for one draw, or ``(B, n_steps)`` when the
        plant's fields, ``x0`` or the config's settings are 1-D arrays of ``B`` draws (scalars broadcast).
        Draws with different ``p`` are padded to the largest and share one compiled kernel. A diverging
        run is returned as it is (huge, infinite or NaN values), not raised.

    Raises:
        ValueError: any input out of range, or a controller / option pair without a meaning (projection
            for the oracle), before anything is computed.
    """
    if isinstance(controller, Controller):
        register_controller(controller)
    control = resolve_controller(controller)
    chosen = _fields(fields)
    steps = _validate.non_negative_int("n_steps", n_steps)
    if steps.ndim != 0 or int(steps) < 1:
        raise ValueError(f"n_steps must be a whole number >= 1, got {n_steps!r}")
    fields = check_plant(plant)
    history = int(np.max(fields["d"])) + 2
    for name, values in (("d_after", (d_after,)), ("jitter", jitter), ("delay_ramp", delay_ramp)):
        for value in values if values is not None and values[0] is not None else ():  # every delay a packet has
            history = max(history, int(np.max(_validate.non_negative_int(name, value))) + 2)
    params, start, history_length, batch = build_draws(plant, config, x0, history_length=history)
    n_draws = params.phi.shape[0]
    values, flags = _stress_values(
        n_draws,
        control,
        d_hat,
        np.broadcast_to(config.p, (n_draws,)),
        noise_std,
        noise_seed,
        u_max,
        drift,
        continuous,
        delay_change_step,
        d_after,
        T,
    )
    p = np.broadcast_to(config.p, (n_draws,))
    if jitter is not None or delay_ramp is not None:
        more, on = _packet_values(p, jitter, jitter_seed, delay_ramp, n_draws)
        values.update(more)
        flags.update(on)
    if disturbance is not None:
        more, on = _disturbance_values(disturbance, disturbance_seed, disturbance_kind, T, n_draws)
        values.update(more)
        flags.update(on)
    scenario = Scenario(
        controller=control.name if isinstance(controller, Controller) else controller,
        controller_options=tuple(dict(controller_options or {}).items()),
        options=config.options,
        **flags,
    )
    if "V" not in chosen:
        scenario = dataclasses.replace(scenario, lyapunov=False)
    stress = stress_params(n_draws, **values) if scenario.needs_stress_params else None
    on = _devices(devices, n_draws)
    with np.errstate(all="ignore"):
        info = _run(params, start, stress, int(steps), history_length, scenario, chosen, on)
    if batch is None:
        info = jax.tree.map(lambda a: a[0], info)
    return Trajectory(*info)
