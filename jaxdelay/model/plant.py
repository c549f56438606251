"""The plant: a scalar system with input delay, sampled by zero-order hold.

Continuous time (4): ``xdot = a x + b u(t - tau)``. Sampling with period ``T`` and writing the delay as
``tau = d T + eps`` with ``0 <= eps < T`` gives the discrete plant (5)::

    x[k+1] = phi x[k] + gamma1 u[k-d] + gamma2 u[k-d-1]

with ``phi = exp(a T)``, ``gamma1 = b * int_0^(T-eps) exp(a s) ds`` and
``gamma2 = b * int_(T-eps)^T exp(a s) ds``: during the first ``eps`` of a sampling interval the
hold still applies the older input.

Plants of higher order (``[plant] model``, ``jaxdelay.study.spec``) put (4) behind extra first-order sections,
an actuator lag or poles and zeros (``cascade``), and sample the whole state by the same exact hold with the
fractional delay, the vector form of (5), through Van Loan's augmented matrix exponential (``van_loan``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import expm

from jaxdelay import _validate

__all__ = [
    "MAX_ORDER",
    "PLANT_MODELS",
    "DiscretePlant",
    "SampledStateSpace",
    "cascade",
    "delay_bound_steps",
    "discretize",
    "state_space_zoh",
    "van_loan",
    "zoh",
]

# tau / T computed in floating point misses an integer by a few ulps (0.3 / 0.1 = 2.9999999999999996).
# A quotient that close to an integer is taken as that integer, so tau = 3 T means d = 3, eps = 0 and not
# d = 2, eps = T - 1e-17. 8 ulps covers the division plus the rounding of tau and T themselves.
_INTEGER_SNAP_ULPS = 8


class DiscretePlant(NamedTuple):
    """The sampled plant (5): ``x[k+1] = phi x[k] + gamma1 u[k-d] + gamma2 u[k-d-1]``.

    Each field is a scalar for one plant or a 1-D array of draws. A pytree, so it passes through
    ``jax.vmap`` and ``jax.jit`` as it is.
    """

    phi: object  # shape=() or (B,), float: exp(a T)
    gamma1: object  # shape=() or (B,), float: weight of u[k-d]
    gamma2: object  # shape=() or (B,), float: weight of u[k-d-1]
    d: object  # shape=() or (B,), int: whole-step part of the delay


def _snapped_floor(ratio, xp=jnp):
    """floor(ratio), except that a ratio within a few ulps of an integer is that integer.

    ``xp`` is ``jax.numpy`` (traceable) or ``numpy`` (host side: starts no JAX backend).
    """
    nearest = xp.round(ratio)
    close = xp.abs(ratio - nearest) <= _INTEGER_SNAP_ULPS * np.finfo(np.float64).eps * xp.maximum(1.0, ratio)
    return xp.where(close, nearest, xp.floor(ratio))


# Below this |z| exprel uses its Taylor series 1 + z/2 + z^2/6: the first term dropped, z^3/24, is
# under 5e-17 there (half an ulp of 1), and unlike expm1(z)/z the series has the right derivative at 0.
_EXPREL_SERIES_BELOW = 1e-5


def _exprel(z, xp=jnp):
    """expm1(z) / z, equal to 1 at z = 0, accurate (and smooth) for every z: no cancellation as z -> 0."""
    small = xp.abs(z) < _EXPREL_SERIES_BELOW
    safe = xp.where(small, 1.0, z)
    return xp.where(small, 1.0 + z * (0.5 + z / 6.0), xp.expm1(safe) / safe)


def zoh(a, b, tau, T, xp=jnp) -> DiscretePlant:
    """Exact zero-order-hold sampling of (4); pure and traceable, no input checks (see ``discretize``).

    ``xp`` is ``jax.numpy`` (traceable; the sweeps and ``discretize``) or ``numpy`` (host side: starts no
    JAX backend, for settings built before devices are chosen, such as ``NominalTheta0``).
    """
    a, b, tau, T = (xp.asarray(v, dtype=xp.float64) for v in (a, b, tau, T))
    d = _snapped_floor(tau / T, xp)
    eps = xp.clip(tau - d * T, 0.0, T)
    held = T - eps  # how long u[k-d] acts within the interval
    # int_0^h exp(a s) ds = h * exprel(a h): exact at a = 0 and free of cancellation as a -> 0.
    gamma1 = b * held * _exprel(a * held, xp)
    # int_(T-eps)^T exp(a s) ds = exp(a (T-eps)) * int_0^eps exp(a s) ds, again without cancellation.
    gamma2 = b * xp.exp(a * held) * eps * _exprel(a * eps, xp)
    return DiscretePlant(xp.exp(a * T), gamma1, gamma2, d.astype(xp.int64))


def discretize(a, b, tau, T) -> DiscretePlant:
    """Sample ``xdot = a x + b u(t - tau)`` (4) with period ``T`` by exact zero-order hold.

    Args:
        a, b: plant parameters, finite; scalars or 1-D arrays of draws.
        tau: input delay, ``>= 0``. Split as ``tau = d T + eps`` with ``0 <= eps < T``; a ``tau`` within a
            few ulps of a whole multiple of ``T`` counts as that multiple (``eps = 0``).
        T: sampling period, ``> 0``.

    Returns:
        ``DiscretePlant(phi, gamma1, gamma2, d)`` of (5), with ``phi = exp(a T)``,
        ``gamma1 = b int_0^(T-eps) exp(a s) ds`` and ``gamma2 = b int_(T-eps)^T exp(a s) ds``.

    Raises:
        ValueError: non-finite ``a`` or ``b``, ``tau < 0``, ``T <= 0``, mismatched batch lengths, or
            ``a T`` so large that ``phi`` overflows.

    >>> plant = discretize(0.0, 2.0, 0.25, 0.1)   # an integrator, tau = 2 T + 0.05
    >>> int(plant.d), round(float(plant.gamma1), 12), round(float(plant.gamma2), 12)
    (2, 0.1, 0.1)
    """
    fields = {
        "a": _validate.as_float_array("a", a),
        "b": _validate.as_float_array("b", b),
        "tau": _validate.non_negative("tau", tau),
        "T": _validate.positive("T", T),
    }
    _validate.batch_size(fields)
    plant = zoh(**fields)
    for name in ("phi", "gamma1", "gamma2"):
        if not np.all(np.isfinite(np.asarray(getattr(plant, name)))):
            raise ValueError(f"{name} overflows float64: a * T (phi = exp(a T), needs a * T < 709) or b is too large")
    return plant


def delay_bound_steps(tau_p, T):
    """The delay bound in steps, ``p``, from the bound ``tau_p`` on the delay (Assumption 1).

    Assumption 1 asks ``p T <= tau_p <= (p + 1) T``; this returns ``p = floor(tau_p / T)``. When
    ``tau_p`` is a whole multiple of ``T`` both that multiple and the one below satisfy the assumption;
    the larger is returned so that every delay ``tau <= tau_p`` has ``d = floor(tau / T) <= p``.

    >>> int(delay_bound_steps(0.55, 0.1))
    5
    """
    tau_p = _validate.non_negative("tau_p", tau_p)
    T = _validate.positive("T", T)
    _validate.batch_size({"tau_p": tau_p, "T": T})
    return _snapped_floor(tau_p / T, np).astype(np.int64)


# --- plants of higher order ----------------------------------------------------------------------------

#: ``[plant] model``: the paper's first-order plant (4), the default, and two that add dynamics (4) leaves out.
PLANT_MODELS = ("first_order", "actuator_lag", "state_space")
#: The largest order of a higher-order plant: (4)'s own pole and at most ``MAX_ORDER - 1`` extra ones.
MAX_ORDER = 6


class SampledStateSpace(NamedTuple):
    """A higher-order plant sampled by zero-order hold with the fractional delay, the vector form of (5)::

        z[k+1] = Phi z[k] + gamma1 u[k-d] + gamma2 u[k-d-1],   y[k] = c' z[k]

    The delay ``d`` is ``DrawParams.d`` (a delay change moves it). Shapes for one draw; a batch adds an axis
    (leading on the host, trailing in the kernel). A pytree, so it passes through ``jax.vmap`` and ``jax.jit``.
    """

    Phi: object  # shape=(n, n): exp(A T)
    gamma1: object  # shape=(n,): int_0^(T-eps) exp(A s) ds B, the weight of u[k-d]
    gamma2: object  # shape=(n,): exp(A (T-eps)) int_0^eps exp(A s) ds B, the weight of u[k-d-1]
    c: object  # shape=(n,): the output row, y = c' z


def cascade(a, b, poles, inverse_zeros):
    """``(A, B, c)`` of (4)'s plant behind extra first-order sections with unit DC gain, for one draw::

        G(s) = b / (s - a) * prod_i (1 - s / z_i) / (1 - s / p_i)

    Section ``i`` (pole ``p_i < 0``, zero ``z_i`` where ``inverse_zeros[i] = 1 / z_i`` is non-zero, none where
    it is 0) has the state ``w_i``: ``w_i' = p_i w_i + beta_i s_i``, output ``w_i + e_i s_i`` with
    ``e_i = p_i / z_i`` and ``beta_i = -p_i (1 - e_i)``, which is that factor of G. The input ``u`` enters the
    last section; each section feeds the one before, the first feeds (4): ``x' = a x + b s_0``. The state is
    ``z = [x, w_1, ..., w_m]`` and ``y = x`` (``c = e_1``): the regulator measures the paper's x, and a plant at
    rest apart from ``x`` is ``[x, 0, ..., 0]``. Written out, ``A`` is upper triangular with
    ``A[i, j] = beta_i prod_{i<l<j} e_l`` (``beta_0 = b``, ``A[0, 0] = a``, ``A[i, i] = p_i``) and
    ``B[i] = beta_i prod_{l>i} e_l``. For the actuator lag ``t_a v' = -v + u`` the one section has ``p = -1 / t_a``
    and no zero, and ``w`` is ``v`` itself.

    Static size: ``m = len(poles)`` extra states. Pure and traceable.
    """
    m = len(poles)
    e = [poles[i] * inverse_zeros[i] for i in range(m)]
    diagonal = [a, *(poles[i] for i in range(m))]
    beta = [b, *(-poles[i] * (1.0 - e[i]) for i in range(m))]
    zero = jnp.zeros_like(jnp.asarray(a, dtype=jnp.float64))

    def through(lo, hi):  # prod_{lo <= l < hi} e_l: the feedthrough of sections lo .. hi-1 (numbered from 1)
        out = zero + 1.0
        for section in range(lo, hi):
            out = out * e[section - 1]
        return out

    def entry(i, j):
        if j == i:
            return diagonal[i] + zero
        return beta[i] * through(i + 1, j) if j > i else zero

    A = jnp.stack([jnp.stack([entry(i, j) for j in range(m + 1)]) for i in range(m + 1)])
    B = jnp.stack([beta[i] * through(i + 1, m + 1) for i in range(m + 1)])
    c = jnp.stack([zero + 1.0] + [zero] * m)
    return A, B, c


def van_loan(A, B, tau, T):
    """Exact zero-order-hold sampling of ``z' = A z + B u(t - tau)`` with period ``T``, the vector form of (5).

    ``tau = d T + eps`` (``0 <= eps < T``, snapped as ``zoh`` snaps it). Van Loan's augmented exponential
    ``expm([[A, B], [0, 0]] h) = [[exp(A h), int_0^h exp(A s) ds B], [0, 1]]`` gives, with ``h = T``, ``T - eps``
    and ``eps``: ``Phi = exp(A T)``, ``gamma1 = int_0^(T-eps) exp(A s) ds B`` (u[k-d] acts for the last
    ``T - eps`` of the interval) and ``gamma2 = exp(A (T-eps)) int_0^eps exp(A s) ds B`` (u[k-d-1] acts for the
    first ``eps``, then the state it moved evolves freely). ``jax.scipy.linalg.expm``: traceable, computed once
    per draw on the host's sampled columns, never per step. Returns ``(Phi, gamma1, gamma2, d)``.
    """
    A, B, tau, T = (jnp.asarray(v, dtype=jnp.float64) for v in (A, B, tau, T))
    n = A.shape[-1]
    M = jnp.zeros((n + 1, n + 1)).at[:n, :n].set(A).at[:n, n].set(B)
    d = _snapped_floor(tau / T)
    eps = jnp.clip(tau - d * T, 0.0, T)
    whole, held, early = (expm(M * h) for h in (T, T - eps, eps))
    return whole[:n, :n], held[:n, n], held[:n, :n] @ early[:n, n], d.astype(jnp.int64)


def state_space_zoh(a, b, tau, T, poles, inverse_zeros):
    """One draw's higher-order plant (``cascade``) sampled by ``van_loan``: ``(SampledStateSpace, d)``.

    ``poles`` and ``inverse_zeros`` are 1-D of one static length, the extra sections; pure and traceable, no
    input checks (the spec's parser checks the ranges: ``jaxdelay.study.parse``)."""
    A, B, c = cascade(a, b, poles, inverse_zeros)
    Phi, gamma1, gamma2, d = van_loan(A, B, tau, T)
    return SampledStateSpace(Phi, gamma1, gamma2, c), d
