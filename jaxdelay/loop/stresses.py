"""Real-world stresses on the closed loop: measurement noise, actuator saturation, drift, a delay change.

At step k the controller sees ``x_seen = x_k + noise_std w_k`` (``measured``); the actuator applies
``clip(u_k, -u_max, u_max)`` (``actuated``); the plant (5) moves with its step-k parameters (``plant_at``):
``phi, gamma1, gamma2`` re-sampled by ZOH from ``a(t_k) = a + drift t_k`` (``t_k = k T``, exact ZOH each
step, ``jaxdelay.model.plant.zoh``; the delay d is held), and the delay ``d`` before step
``delay_change_step``, ``d_after`` from it on. Metrics measure the true ``x_k`` and the applied ``u_k``.

Which stresses are present is static (``jaxdelay.options.Scenario``): a stress that is absent is not in the
compiled code at all. Per draw the values are arrays (``StressParams``), and a draw whose value means "off"
(``noise_std = 0``, ``u_max = inf``, ``drift = 0``, a change after the horizon) runs bitwise as the
unstressed loop: the stressed value is selected with ``where``, never computed into the unstressed one
(tests/test_stresses.py).

Noise: ``w_k`` is standard normal from ``fold_in(noise_key, k)``, ``noise_key = fold_in(draw_key,
QUANTITY_ID["noise_stream"])`` in a sweep: a draw's noise depends on its key and step only, so it is the
same whatever the chunk, device or horizon.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxdelay.loop.state import DrawParams, StressParams
from jaxdelay.model.plant import zoh

__all__ = ["NEVER", "actuated", "measured", "noise_keys", "plant_at", "standard_normals", "stress_params"]

#: A step index no run reaches: ``delay_change_step`` when the delay never changes.
NEVER = 2**62


def standard_normals(noise_key, n_steps: int):
    """``w_k``, k < n_steps, of one draw's stream (``noise_key`` shape ``(2,)``) or batch-last ``(2, B)``."""

    def one(key_data):
        key = jax.random.wrap_key_data(key_data)
        return jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(key, k), (), jnp.float64))(jnp.arange(n_steps))

    return one(noise_key) if noise_key.ndim == 1 else jax.vmap(one, in_axes=1, out_axes=1)(noise_key)


def measured(x, stress: StressParams, w, scenario):
    """What the controller sees at step k: ``x_k``, plus ``noise_std w_k`` with measurement noise."""
    if not scenario.noise:
        return x
    return jnp.where(stress.noise_std > 0, x + stress.noise_std * w, x)


def actuated(commanded, stress: StressParams, scenario):
    """``(applied u_k, whether the actuator clipped it)``; the second is None without saturation."""
    if not scenario.saturation:
        return commanded, None
    u = jnp.clip(commanded, -stress.u_max, stress.u_max)
    return u, u != commanded


def plant_at(params: DrawParams, stress: StressParams, scenario, k) -> DrawParams:
    """The plant (5) that moves x_k to x_{k+1}: drifted ZOH gains, the changed delay."""
    if scenario.drift:
        sampled = zoh(stress.a + stress.drift * (k * stress.T), stress.b, stress.tau, stress.T)
        moving = stress.drift != 0
        params = params._replace(
            phi=jnp.where(moving, sampled.phi, params.phi),
            gamma1=jnp.where(moving, sampled.gamma1, params.gamma1),
            gamma2=jnp.where(moving, sampled.gamma2, params.gamma2),
        )
    if scenario.delay_change:
        params = params._replace(d=jnp.where(k >= stress.change_step, stress.d_after, params.d))
    return params


# --- host side -----------------------------------------------------------------------------------------


def noise_keys(seed: int, draw_key_id: int, indices) -> np.ndarray:
    """Raw noise keys ``fold_in(fold_in(key(seed), i), draw_key_id)`` of draws ``indices``: ``(len, 2)`` uint32."""
    base = jax.random.key(seed)
    fold = jax.vmap(lambda i: jax.random.key_data(jax.random.fold_in(jax.random.fold_in(base, i), draw_key_id)))
    return np.asarray(fold(jnp.asarray(indices, jnp.int64)))


_STRESS_DEFAULTS = dict(
    d_hat=0,
    noise_std=0.0,
    noise_key=np.zeros(2, np.uint32),
    u_max=np.inf,
    drift=0.0,
    a=0.0,
    b=0.0,
    tau=0.0,
    T=1.0,
    change_step=NEVER,
    d_after=0,
)
_INTEGER_FIELDS = ("d_hat", "change_step", "d_after")


def stress_params(n_draws: int, **values) -> StressParams:
    """Per-draw ``StressParams`` (batch-first numpy) from scalars or arrays; absent fields mean "off"."""
    unknown = sorted(set(values) - set(_STRESS_DEFAULTS))
    if unknown:
        raise ValueError(f"unknown stress fields {unknown}; known: {', '.join(_STRESS_DEFAULTS)}")
    out = {}
    for name, default in _STRESS_DEFAULTS.items():
        value = values.get(name)
        value = default if value is None else value
        dtype = np.uint32 if name == "noise_key" else (np.int64 if name in _INTEGER_FIELDS else np.float64)
        shape = (n_draws, 2) if name == "noise_key" else (n_draws,)
        out[name] = np.ascontiguousarray(np.broadcast_to(np.asarray(value, dtype), shape))
    return StressParams(**out)
