"""Real-world stresses on the closed loop: measurement noise, actuator saturation, drift, a delay change,
packet delays that vary (network jitter, a delay ramp) and an additive disturbance.

At step k the controller sees ``x_seen = x_k + noise_std w_k`` (``measured``); the actuator applies
``clip(u_k, -u_max, u_max)`` (``actuated``); the plant (5) moves with its step-k parameters (``plant_at``):
``phi, gamma1, gamma2`` re-sampled by ZOH from ``a(t_k) = a + drift t_k`` (``t_k = k T``, exact ZOH each
step, ``jaxdelay.model.plant.zoh``; the delay d is held), and the delay ``d`` before step
``delay_change_step``, ``d_after`` from it on. Metrics measure the true ``x_k`` and the applied ``u_k``.

Which stresses are present is static (``jaxdelay.options.Scenario``): a stress that is absent is not in the
compiled code at all. Per draw the values are arrays (``StressParams``), and a draw whose value means "off"
(``noise_std = 0``, ``u_max = inf``, ``drift = 0``, a change after the horizon, every packet at the draw's
own delay, zero disturbance amplitudes) runs bitwise as the unstressed loop: the stressed value is selected
with ``where`` (or, for the packets, is the same history index), never computed into the unstressed one
(tests/test_stresses.py).

Noise: ``w_k`` is standard normal from ``fold_in(noise_key, k)``, ``noise_key = fold_in(draw_key,
QUANTITY_ID["noise_stream"])`` in a sweep: a draw's noise depends on its key and step only, so it is the
same whatever the chunk, device or horizon.

A delay that varies (``Scenario.jitter``, ``Scenario.delay_ramp``): the command ``u_j`` travels to the
actuator as a packet with its own delay ``d_j`` in whole steps, so it arrives at step ``j + d_j``. With
jitter ``d_j`` is uniform on the whole numbers ``jitter_lo .. jitter_hi``, drawn from ``fold_in(jitter_key,
j)`` (``jitter_key = fold_in(draw_key, QUANTITY_ID["jitter_stream"])``: reproducible per draw, whatever the
chunk or device); with the ramp ``d_j = ramp_from + round((ramp_to - ramp_from) j / (n_steps - 1))`` (halves
rounded up, in whole-number arithmetic), a straight line from ``ramp_from`` at step 0 to ``ramp_to`` at the
last step. The receiver: at step k the actuator holds the newest command received so far, the one with the
largest send index ``j`` among those with ``j + d_j <= k``; a command that arrives after (or with) a newer
one is dropped, never applied. Commands before step 0 are zero and have arrived, so the actuator holds 0
until the first packet lands, as the plant's zero input history does. Writing ``v_k`` for the input the
actuator holds at step k, the plant (5) moves with ``x_{k+1} = phi x_k + gamma1 v_k + gamma2 v_{k-1}``:
``v_k`` replaces ``u_{k-d}`` and ``v_{k-1}`` replaces ``u_{k-d-1}``. The delay is whole steps per packet,
and the plant's own sub-sample fraction stays in its ``gamma1, gamma2`` (the ZOH of (4) with its ``tau``):
the simplest reading of (5) for an input sequence that is not a shifted copy of ``u``. With saturation the
held commands are the clipped ones (clipping commutes with holding). The plant's ``d`` is not used; where
every packet has the delay d (``jitter_lo = jitter_hi = d``, ``ramp_from = ramp_to = d``) ``v_k = u_{k-d}``
and the run is bitwise the unstressed one. ``packet_lags`` turns the packet delays into
the indices of ``v_k`` and ``v_{k-1}`` in the plant's input history, once per run before the scan.

Disturbance (``Scenario.disturbance``): ``e_k = disturbance_const + disturbance_sine sin(disturbance_freq k T)
+ disturbance_random r_k`` (frequency in rad/s, ``r_k`` uniform on ``[-1, 1)`` from ``fold_in(disturbance_key,
k)``, ``disturbance_key = fold_in(draw_key, QUANTITY_ID["disturbance_stream"])``), held over each sample. On
the input (``disturbance_state`` false) it is a load disturbance after the actuator and outside the delayed
channel: ``x_{k+1} = (5) + (gamma1 + gamma2) e_k``, ``gamma1 + gamma2 = b int_0^T exp(a s) ds`` the ZOH gain
of (4) with no delay; on the state, ``x_{k+1} = (5) + e_k``. Saturation does not clip it. A regulator without
integral action then leaves ``|x|`` in a band the disturbance sets, which a band relative to ``|x0|`` may
never hold: the sweep's band-settling rule is ``[metrics] settle_abs`` (an absolute band), and the metric
``residual_x`` (``jaxdelay.loop.accumulate``) is the band the last quarter of the run holds.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxdelay.loop.state import DrawParams, StressParams
from jaxdelay.model.plant import zoh

__all__ = [
    "NEVER",
    "actuated",
    "disturbance",
    "disturbed",
    "measured",
    "noise_keys",
    "packet_delays",
    "packet_lags",
    "plant_at",
    "standard_normals",
    "stress_params",
]

#: A step index no run reaches: ``delay_change_step`` when the delay never changes.
NEVER = 2**62


def standard_normals(noise_key, n_steps: int):
    """``w_k``, k < n_steps, of one draw's stream (``noise_key`` shape ``(2,)``) or batch-last ``(2, B)``."""

    def one(key_data):
        key = jax.random.wrap_key_data(key_data)
        return jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(key, k), (), jnp.float64))(jnp.arange(n_steps))

    return one(noise_key) if noise_key.ndim == 1 else jax.vmap(one, in_axes=1, out_axes=1)(noise_key)


def _per_step(draw, key, n_steps: int, *lane):
    """``draw(fold_in(key, k), *lane)`` for k < n_steps, of one draw's stream (``key`` shape ``(2,)``, ``lane``
    scalars) or batch-last (``(2, B)``, ``(B,)``): shape ``(n_steps,)`` or ``(n_steps, B)``."""

    def one(key_data, *args):
        key_ = jax.random.wrap_key_data(key_data)
        return jax.vmap(lambda k: draw(jax.random.fold_in(key_, k), *args))(jnp.arange(n_steps))

    if key.ndim == 1:
        return one(key, *lane)
    return jax.vmap(one, in_axes=(1, *(0,) * len(lane)), out_axes=1)(key, *lane)


def packet_delays(stress: StressParams, scenario, n_steps: int):
    """``d_j``, j < n_steps, the delay of each command's packet (module docstring); shape ``(n_steps, ...)``."""
    if scenario.jitter:
        return _per_step(
            lambda key, lo, hi: jax.random.randint(key, (), lo, hi + 1, jnp.int64),
            stress.jitter_key,
            n_steps,
            stress.jitter_lo,
            stress.jitter_hi,
        )
    k = jnp.arange(n_steps, dtype=jnp.int64).reshape(n_steps, *(1,) * jnp.ndim(stress.ramp_from))
    last = max(n_steps - 1, 1)
    # round(rise k / last) with halves up, exactly: floor((2 rise k + last) / (2 last)).
    return stress.ramp_from + ((stress.ramp_to - stress.ramp_from) * k * 2 + last) // (2 * last)


def packet_lags(delays, history_length: int):
    """For packet delays ``d_j`` (``(n_steps, ...)``): per step k the index in the plant's input history
    ``[u_k, u_{k-1}, ...]`` of ``v_k`` and of ``v_{k-1}`` (module docstring), two int arrays like ``delays``.

    ``v_k`` is ``u_{k-m}`` for the smallest ``m`` whose command has arrived, ``d_{k-m} <= m`` (the newest
    received); commands before step 0 count as arrived with delay 0. Every ``d_j <= history_length - 2``, so
    the command ``history_length - 2`` steps back has always arrived and the search stops inside the history.
    ``v_{k-1}`` is step k-1's choice, one entry further back in step k's history (step -1 holds ``u_{-1}``).
    """
    n_steps = delays.shape[0]
    padded = jnp.concatenate([jnp.zeros((history_length, *delays.shape[1:]), delays.dtype), delays])
    lag = jnp.full(delays.shape, history_length - 1, delays.dtype)
    for m in range(history_length - 1, -1, -1):  # the last write is the smallest m that has arrived
        sent = padded[history_length - m : history_length - m + n_steps]  # d_{k-m}
        lag = jnp.where(sent <= m, m, lag)
    previous = jnp.concatenate([jnp.zeros_like(lag[:1]), lag[:-1]]) + 1
    return lag, previous


def disturbance(stress: StressParams, n_steps: int):
    """``e_k``, k < n_steps (module docstring); shape ``(n_steps, ...)``."""
    k = jnp.arange(n_steps, dtype=jnp.float64).reshape(n_steps, *(1,) * jnp.ndim(stress.disturbance_sine))
    r = _per_step(lambda key: jax.random.uniform(key, (), jnp.float64, -1.0, 1.0), stress.disturbance_key, n_steps)
    sine = stress.disturbance_sine * jnp.sin(stress.disturbance_freq * (k * stress.T))
    return stress.disturbance_const + sine + stress.disturbance_random * r


def disturbed(x_next, params: DrawParams, stress: StressParams, e, scenario):
    """``x_{k+1}`` with the disturbance ``e_k`` added, on the input (through the ZOH gain) or on the state."""
    if not scenario.disturbance:
        return x_next
    gain = jnp.where(stress.disturbance_state, 1.0, params.gamma1 + params.gamma2)
    on = (stress.disturbance_const != 0) | (stress.disturbance_sine != 0) | (stress.disturbance_random != 0)
    return jnp.where(on, x_next + gain * e, x_next)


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
    jitter_lo=0,
    jitter_hi=0,
    jitter_key=np.zeros(2, np.uint32),
    ramp_from=0,
    ramp_to=0,
    disturbance_const=0.0,
    disturbance_sine=0.0,
    disturbance_freq=0.0,
    disturbance_random=0.0,
    disturbance_key=np.zeros(2, np.uint32),
    disturbance_state=False,
)
_INTEGER_FIELDS = ("d_hat", "change_step", "d_after", "jitter_lo", "jitter_hi", "ramp_from", "ramp_to")
_KEY_FIELDS = ("noise_key", "jitter_key", "disturbance_key")


def stress_params(n_draws: int, **values) -> StressParams:
    """Per-draw ``StressParams`` (batch-first numpy) from scalars or arrays; absent fields mean "off"."""
    unknown = sorted(set(values) - set(_STRESS_DEFAULTS))
    if unknown:
        raise ValueError(f"unknown stress fields {unknown}; known: {', '.join(_STRESS_DEFAULTS)}")
    out = {}
    for name, default in _STRESS_DEFAULTS.items():
        value = values.get(name)
        value = default if value is None else value
        dtype = np.uint32 if name in _KEY_FIELDS else (np.int64 if name in _INTEGER_FIELDS else np.float64)
        dtype = bool if name == "disturbance_state" else dtype
        shape = (n_draws, 2) if name in _KEY_FIELDS else (n_draws,)
        out[name] = np.ascontiguousarray(np.broadcast_to(np.asarray(value, dtype), shape))
    return StressParams(**out)
