"""The kernel's padded per-draw inputs (``DrawParams``, ``Start``), built on the host from checked values.

``draw_inputs`` builds them from per-draw columns whose values are already checked (a sweep's sampled
columns: the spec has validated their ranges); ``build_draws`` checks a ``DiscretePlant``, a
``RegulatorConfig`` and ``x0`` first, as ``simulate`` needs. Both pad vectors to one length ``n`` and keep
one plant input-history length, so that a sweep's chunks all share one compiled kernel. ``with_values``
replaces the real-valued columns of inputs built so, traceably: the path along which the worst-case search
(``jaxdelay.falsify.worst``) differentiates the kernel's metrics.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxdelay import _validate
from jaxdelay.loop.state import DrawParams, Start
from jaxdelay.model import regulator as reg
from jaxdelay.model import rls_ud
from jaxdelay.model.config import RegulatorConfig, padded_settings, scalar_covariance
from jaxdelay.model.plant import DiscretePlant

__all__ = ["build_draws", "check_plant", "draw_inputs", "with_values"]


def check_plant(plant: DiscretePlant) -> dict[str, np.ndarray]:
    """A ``DiscretePlant``'s fields as checked host arrays (finite gains, whole ``d >= 0``)."""
    if not isinstance(plant, DiscretePlant):
        raise ValueError(f"plant must be a DiscretePlant (see jaxdelay.discretize), got {type(plant).__name__}")
    return {
        "phi": _validate.as_float_array("plant.phi", plant.phi),
        "gamma1": _validate.as_float_array("plant.gamma1", plant.gamma1),
        "gamma2": _validate.as_float_array("plant.gamma2", plant.gamma2),
        "d": _validate.non_negative_int("plant.d", plant.d),
    }


# Compiled once per shape: un-jitted, the vmap re-traced on every sweep chunk (a tenth of a sweep's time).
_true_thetas = jax.jit(jax.vmap(reg.true_theta, in_axes=(0, 0, 0, 0, None)), static_argnums=4)


def _initial_factors(P0_setting, P0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(U0, d0)`` of the padded ``P0`` for rls="ud": a scalar P0 is diagonal (``U0 = I``); a matrix P0
    is the same for every draw (it needs a single p), so it is factorized once."""
    n_draws, n = P0.shape[:2]
    if np.ndim(P0_setting) <= 1:
        return np.broadcast_to(np.eye(n), P0.shape), np.ascontiguousarray(np.diagonal(P0, axis1=1, axis2=2))
    U0, d0 = rls_ud.factors_from_covariance(P0[0])
    return np.broadcast_to(U0, P0.shape), np.broadcast_to(d0, (n_draws, n))


def draw_inputs(columns, *, n: int, rls: str, theta0=None, plant=None) -> tuple[DrawParams, Start]:
    """The kernel's padded inputs for per-draw columns that are already checked.

    Args:
        columns: ``phi, gamma1, gamma2`` (float), ``d`` (int), ``x0``, ``p`` (int), ``phi_min``,
            ``gamma_min``, ``P0`` (a scalar per draw, or one matrix for a single ``p``) and ``k0`` (int),
            each one value per draw (1-D, one length) or one value for all.
        n: padded vector length, at least ``p_max + 3``.
        rls: the form of (18) (``Options.rls``): ``"ud"`` adds the initial U-D factors to ``Start``.
        theta0: one initial estimate (length ``p + 3``, a single ``p``), or ``None`` for the paper's.
        plant: a higher-order plant (``jaxdelay.model.plant.SampledStateSpace``, one per draw) that runs instead
            of (5), or ``None``. Past order 1 it has no theta of (6), so no draw is ``representable`` (the metrics
            that need the true theta read "undefined"); ``phi, gamma1, gamma2`` are then its first-order part's.
    """
    per_draw = ("phi", "gamma1", "gamma2", "d", "x0", "p", "phi_min", "gamma_min", "k0")
    n_draws = max(np.size(columns[name]) for name in per_draw + (("P0",) if np.ndim(columns["P0"]) <= 1 else ()))
    draws = {
        name: np.broadcast_to(np.asarray(columns[name]), (n_draws,)) for name in ("phi", "gamma1", "gamma2", "d", "x0")
    }
    settings = padded_settings(
        n_draws,
        n,
        p=columns["p"],
        phi_min=columns["phi_min"],
        gamma_min=columns["gamma_min"],
        P0=columns["P0"],
        k0=columns["k0"],
        theta0=theta0,
    )
    params = DrawParams(
        phi=draws["phi"],
        gamma1=draws["gamma1"],
        gamma2=draws["gamma2"],
        d=draws["d"],
        mask=settings["mask"],
        phi_min=settings["phi_min"],
        gamma_min=settings["gamma_min"],
        k0=settings["k0"],
        theta_true=_true_thetas(draws["phi"], draws["gamma1"], draws["gamma2"], draws["d"], n),
        # A plant of order 1 is (5) itself (its phi, gamma1, gamma2); one of higher order has no theta of (6).
        representable=reg.representable(draws["gamma2"], draws["d"], settings["p"])
        & (plant is None or np.shape(plant.Phi)[-1] == 1),
        plant=plant,
    )
    start = Start(
        x0=draws["x0"],
        P0=settings["P0"],
        P0_inv=settings["P0_inv"],
        theta0=settings["theta0"],
        factors0=_initial_factors(columns["P0"], settings["P0"]) if rls == "ud" else (),
    )
    return params, start


def with_values(params: DrawParams, start: Start, columns) -> tuple[DrawParams, Start]:
    """``draw_inputs``' result with the per-draw values of ``columns`` put in, traceable and differentiable in
    the real ones: ``phi, gamma1, gamma2, x0, phi_min, gamma_min`` and a scalar ``P0`` per draw (each of shape
    ``(B,)``); ``d`` is set as given (it moves ``theta_true``); the whole-number structure (``p``, so the mask,
    ``k0``, ``theta0``) stays that of ``params`` and ``start``.

    Equal bit for bit to ``draw_inputs`` on the same columns (tests/test_worst.py): the same ``true_theta``,
    ``representable`` and ``scalar_covariance`` produce every field that depends on a value.
    """
    n = params.mask.shape[1]
    d = jnp.asarray(columns["d"], jnp.int64)
    p = jnp.asarray(columns["p"], jnp.int64)
    P0, P0_inv = scalar_covariance(jnp.asarray(columns["P0"], jnp.float64), params.mask, jnp)
    params = params._replace(
        phi=columns["phi"],
        gamma1=columns["gamma1"],
        gamma2=columns["gamma2"],
        d=d,
        phi_min=columns["phi_min"],
        gamma_min=columns["gamma_min"],
        theta_true=jax.vmap(reg.true_theta, in_axes=(0, 0, 0, 0, None))(
            columns["phi"], columns["gamma1"], columns["gamma2"], d, n
        ),
        representable=reg.representable(columns["gamma2"], d, p),
    )
    factors0 = (start.factors0[0], jnp.diagonal(P0, axis1=1, axis2=2)) if start.factors0 else ()
    return params, start._replace(x0=columns["x0"], P0=P0, P0_inv=P0_inv, factors0=factors0)


def build_draws(
    plant: DiscretePlant, config: RegulatorConfig, x0, *, n: int | None = None, history_length: int | None = None
):
    """Checked, padded per-draw arrays: ``(DrawParams, Start, history_length, batch)``.

    ``batch`` is ``None`` when every input is a scalar (one draw). By default vectors are padded to
    ``n = p_max + 3`` and the plant keeps ``max d + 2`` past inputs; fixing both across calls lets one
    compiled kernel serve them all.
    """
    fields = check_plant(plant)
    fields["x0"] = _validate.as_float_array("x0", x0)
    batch = _validate.batch_size({**fields, **config.per_draw_fields()})
    if n is None:
        n = config.p_max + 3
    elif n < config.p_max + 3:
        raise ValueError(f"padded length n = {n} is shorter than p_max + 3 = {config.p_max + 3}")
    needed = int(np.max(fields["d"])) + 2
    if history_length is None:
        history_length = needed
    elif history_length < needed:
        raise ValueError(f"history_length = {history_length} cannot hold the inputs of d = {needed - 2}")
    columns = {
        **fields,
        "p": config.p,
        "phi_min": config.phi_min,
        "gamma_min": config.gamma_min,
        "P0": config.P0,
        "k0": config.k0,
    }
    params, start = draw_inputs(columns, n=n, rls=config.rls, theta0=config.theta0)
    return params, start, history_length, batch
