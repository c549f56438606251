"""Per-draw metrics accumulated inside the scan, so a sweep's memory is bounded by its chunk.

The rules are those of ``jaxdelay.metrics`` (the plain-numpy definitions on full trajectories), with
divergence handling on top. Step ``K``, the divergence step, is the first step whose ``x_K`` passes the
divergence bound or whose ``x_K``, ``u_K`` or ``theta_hat_K`` is not finite. From step ``K`` on the draw's
accumulators are frozen. Its loop state runs on (towards overflow and NaN), which harms nothing: every
draw is its own lane of the batch-last arrays, and no metric reads a draw's values past its step ``K``.
(Freezing the loop state too, a select over every state array each step, cost 10-15 % of a step.)

* Every accumulator runs over the steps ``k < K`` (all steps when the draw never diverges).
* ``peak_abs_x`` and ``final_abs_x`` also take ``|x_K|`` when it is finite: the over-bound value is the
  evidence of divergence. So every metric is finite.
* ``settle_step`` is -1 for a diverged draw; ``outcome`` indexes ``metrics.OUTCOMES``.
* Lyapunov metrics need the true theta, so they are only defined where the plant is representable
  (``d <= p``): elsewhere ``n_lyapunov_increase = -1``, ``max_lyapunov_increase = 0`` and
  ``final_theta_error = -1``.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxdelay import kernel, metrics
from jaxdelay.regulator import ordered_sum

# V is a quadratic form in P^-1, accumulated over hundreds of steps: a rise smaller than this, relative
# to V, is rounding, not a failure of (27). Steps where L is inactive satisfy (32) to about 1e-13 here.
LYAPUNOV_RISE_RTOL = 1e-9

CONVERGED, NOT_SETTLED, DIVERGED, NON_FINITE = (
    metrics.OUTCOMES.index(name) for name in ("converged", "not_settled", "diverged", "non_finite")
)


class MetricSettings(NamedTuple):
    """Static metric settings of a sweep (closed over, not mapped)."""

    settle_tol: float  # relative settling tolerance, see metrics.settle_threshold
    divergence_bound: float  # absolute bound on |x|


class Accumulator(NamedTuple):
    """The running metrics of one draw, carried through the scan beside the loop state."""

    alive: jax.Array  # shape=(), bool: no divergence step yet
    diverge_step: jax.Array  # shape=(), int: K, or -1
    non_finite: jax.Array  # shape=(), bool: the divergence was a NaN or infinity
    last_violation: jax.Array  # shape=(), int: last k < K with |x_k| above the settling threshold, or -1
    peak_abs_x: jax.Array  # shape=(), float
    peak_abs_u: jax.Array  # shape=(), float
    final_abs_x: jax.Array  # shape=(), float
    n_projection: jax.Array  # shape=(), int
    n_lyapunov_increase: jax.Array  # shape=(), int
    max_lyapunov_increase: jax.Array  # shape=(), float
    V_prev: jax.Array  # shape=(), float: V_{k-1}
    theta_error: jax.Array  # shape=(), float: |theta - theta_hat_k| at the last step k < K


def _start(x0) -> Accumulator:
    """Accumulators of ``x0``'s shape: one per draw (``()`` for one draw, ``(B,)`` batch-last)."""
    zero_f, zero_i, false = jnp.zeros_like(x0), jnp.zeros(x0.shape, jnp.int64), jnp.zeros(x0.shape, bool)
    return Accumulator(
        alive=~false, diverge_step=zero_i - 1, non_finite=false, last_violation=zero_i - 1,
        peak_abs_x=zero_f, peak_abs_u=zero_f, final_abs_x=zero_f, n_projection=zero_i, n_lyapunov_increase=zero_i,
        max_lyapunov_increase=zero_f, V_prev=zero_f, theta_error=zero_f,
    )


def _observe(acc: Accumulator, info: kernel.StepInfo, k, threshold, params, settings) -> Accumulator:
    """Fold step k's values into the accumulator (a no-op once the draw has diverged)."""
    abs_x = jnp.abs(info.x)
    x_finite = jnp.isfinite(info.x)
    finite = x_finite & jnp.isfinite(info.u) & jnp.all(jnp.isfinite(info.theta_hat), axis=0)
    diverges_now = acc.alive & (~finite | (abs_x > settings.divergence_bound))
    normal = acc.alive & ~diverges_now  # step k < K: every accumulator takes it
    shows_x = normal | (diverges_now & x_finite)  # peak and final also take a finite x_K
    rise = info.V - acc.V_prev
    rose = normal & params.representable & (k > 0) & (rise > LYAPUNOV_RISE_RTOL * acc.V_prev)
    theta_error = jnp.sqrt(ordered_sum((params.theta_true - info.theta_hat) ** 2))
    return Accumulator(
        alive=acc.alive & ~diverges_now,
        diverge_step=jnp.where(diverges_now, k, acc.diverge_step),
        non_finite=acc.non_finite | (diverges_now & ~finite),
        last_violation=jnp.where(normal & (abs_x > threshold), k, acc.last_violation),
        peak_abs_x=jnp.where(shows_x, jnp.maximum(acc.peak_abs_x, abs_x), acc.peak_abs_x),
        peak_abs_u=jnp.where(normal, jnp.maximum(acc.peak_abs_u, jnp.abs(info.u)), acc.peak_abs_u),
        final_abs_x=jnp.where(shows_x, abs_x, acc.final_abs_x),
        n_projection=acc.n_projection + (normal & info.projected),
        n_lyapunov_increase=acc.n_lyapunov_increase + rose,
        max_lyapunov_increase=jnp.where(rose, jnp.maximum(acc.max_lyapunov_increase, rise), acc.max_lyapunov_increase),
        V_prev=jnp.where(normal, info.V, acc.V_prev),
        theta_error=jnp.where(normal, theta_error, acc.theta_error),
    )


def _finish(acc: Accumulator, x0, n_steps: int, params) -> dict[str, jax.Array]:
    """The per-draw metric columns from the final accumulator."""
    settled_from = acc.last_violation + 1
    settle_step = jnp.where(acc.alive & (settled_from < n_steps), settled_from, -1)
    outcome = jnp.where(
        acc.alive,
        jnp.where(settle_step >= 0, CONVERGED, NOT_SETTLED),
        jnp.where(acc.non_finite, NON_FINITE, DIVERGED),
    )
    abs_x0 = jnp.abs(x0)
    # x0 = 0: the loop stays at rest (u = 0, x = 0), so the ratio is defined as 0.
    peak_ratio = jnp.where(abs_x0 > 0, acc.peak_abs_x / jnp.where(abs_x0 > 0, abs_x0, 1.0), 0.0)
    defined = params.representable
    return {
        "settle_step": settle_step,
        "peak_abs_x": acc.peak_abs_x,
        "peak_abs_u": acc.peak_abs_u,
        "final_abs_x": acc.final_abs_x,
        "peak_ratio": peak_ratio,
        "diverge_step": acc.diverge_step,
        "outcome": outcome.astype(jnp.int8),
        "n_projection": acc.n_projection,
        "n_lyapunov_increase": jnp.where(defined, acc.n_lyapunov_increase, -1),
        "max_lyapunov_increase": jnp.where(defined, acc.max_lyapunov_increase, 0.0),
        "final_theta_error": jnp.where(defined, acc.theta_error, -1.0),
        "representable": defined,
    }


def rollout_metrics(params: kernel.DrawParams, start: kernel.Start, *, n_steps: int, history_length: int,
                    settings: MetricSettings, options: kernel.Options = kernel.Options()) -> dict[str, jax.Array]:
    """Run one draw for ``n_steps`` steps and return its metrics, keeping no trajectory."""
    init = kernel.initial_state(params, start, history_length, options)
    x0 = start.x0
    threshold = jnp.where(x0 != 0, settings.settle_tol * jnp.abs(x0), settings.settle_tol)

    def body(carry, _):
        loop, acc = carry
        advanced, info = kernel.step(params, loop, options)
        return (advanced, _observe(acc, info, loop.k, threshold, params, settings)), None

    (_, acc), _ = jax.lax.scan(body, (init, _start(x0)), None, length=n_steps)
    return _finish(acc, x0, n_steps, params)


def batch_metrics(params, start, *, n_steps: int, history_length: int, settings: MetricSettings,
                  options: kernel.Options = kernel.Options()):
    """``rollout_metrics`` over a leading draw axis (not jitted: the sweep jits and shards it)."""
    return kernel.batched(
        partial(rollout_metrics, n_steps=n_steps, history_length=history_length, settings=settings, options=options)
    )(params, start)
