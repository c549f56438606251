"""The plant: a scalar system with input delay, sampled by zero-order hold.

Continuous time (4): ``xdot = a x + b u(t - tau)``. Sampling with period ``T`` and writing the delay as
``tau = d T + eps`` with ``0 <= eps < T`` gives the discrete plant (5)::

    x[k+1] = phi x[k] + gamma1 u[k-d] + gamma2 u[k-d-1]

with ``phi = exp(a T)``, ``gamma1 = b * int_0^(T-eps) exp(a s) ds`` and
``gamma2 = b * int_(T-eps)^T exp(a s) ds``: during the first ``eps`` of a sampling interval the
hold still applies the older input.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from jaxdelay import _validate

__all__ = ["DiscretePlant", "delay_bound_steps", "discretize", "zoh"]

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
