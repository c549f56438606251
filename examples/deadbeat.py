"""A controller of your own, in your own file: a fixed-gain deadbeat law designed for a nominal plant.

It is the kind of design the paper's adaptive regulator competes with: a designer who believes the plant is
``xdot = a x + b u(t - tau)`` with nominal ``a``, ``b`` and ``tau`` samples it (5) with the sampling period ``T``,
predicts ``x_{k+d+1}`` from the measured ``x_k`` and its own past commands, and cancels it. On the nominal plant
it settles in ``d + 2`` steps; how far from nominal it keeps working is what a sweep over random plants finds.

It is written for one draw (scalars) against ``jaxdelay``'s public protocol; the package maps it over the draws.
Run it beside the paper's regulator (``examples/deadbeat.toml``)::

    cd examples
    jaxdelay sweep deadbeat.toml --out ../jaxdelay-out/deadbeat && jaxdelay compare ../jaxdelay-out/deadbeat

(``jaxdelay`` imports ``deadbeat`` from the current directory, as ``python -m`` does.)
"""

from __future__ import annotations

import jax.numpy as jnp

import jaxdelay as jd


def _nominal(a: float, b: float, tau: float, T):
    """The nominal plant sampled by zero-order hold, (5): ``(phi, gamma1, gamma2, d)``, ``tau = d T + eps``."""
    d = jnp.floor(tau / T).astype(jnp.int64)
    eps = tau - d * T

    def integral(t):  # int_0^t exp(a s) ds, also for a = 0
        return t if a == 0.0 else jnp.expm1(a * t) / a

    phi = jnp.exp(a * T)
    return phi, b * integral(T - eps), b * jnp.exp(a * (T - eps)) * integral(eps), d


def init(known, options):
    del known, options
    return ()  # a fixed-gain law keeps no state of its own: its past commands come as u_past


def step(known, options, state, x, k, u_past):
    """``u_k = -phi z_k / (phi gamma1 + gamma2)``, ``z_k`` the nominal ``x_{k+d+1}`` with ``u_k = 0``."""
    del k
    phi, g1, g2, d = _nominal(options.a, options.b, options.tau, known.T)
    # z_k = phi^{d+1} x_k + sum_{i >= 1} c_i u_{k-i}, c_i = phi^i g1 [i <= d] + phi^{i-1} g2 [i <= d + 1].
    i = jnp.arange(1, u_past.shape[0] + 1)
    c = jnp.where(i <= d, phi**i * g1, 0.0) + jnp.where(i <= d + 1, phi ** (i - 1) * g2, 0.0)
    z = phi ** (d + 1) * x + jnp.dot(c, u_past)
    u = -phi * z / (phi * g1 + g2)
    return state, u, jd.Report(eta=z, eta_hat=z)


def check(options):
    if not options.b > 0:
        raise ValueError(f"controller.b must be > 0 (the nominal input gain), got {options.b!r}")
    if not options.tau >= 0:
        raise ValueError(f"controller.tau must be >= 0 (the nominal delay, s), got {options.tau!r}")


#: Named in a spec as ``controller = "deadbeat:DEADBEAT"`` (module ``deadbeat`` on the import path).
DEADBEAT = jd.Controller(
    name="deadbeat",
    init=init,
    step=step,
    options={"a": 0.5, "b": 10.0, "tau": 0.2},
    check=check,
    told=("T",),
)
