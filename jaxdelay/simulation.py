"""``simulate``: one plant or a batch of plants under the regulator, full trajectories returned."""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np

from jaxdelay import _validate, kernel, rls_factored
from jaxdelay import regulator as reg
from jaxdelay.config import RegulatorConfig
from jaxdelay.plant import DiscretePlant


class Trajectory(NamedTuple):
    """A closed-loop run, every array indexed by step ``k = 0 .. n_steps-1`` (after a draw axis in a batch).

    Attributes:
        x: state ``x_k``; ``x[..., 0]`` is ``x0``.
        u: input ``u_k`` applied at step k (15).
        eta: ``eta_k`` of (8) (``eta_0 = x0``: the input history starts at zero).
        eta_hat: ``eta_hat_k`` of (9).
        theta_hat: estimate ``theta_hat_k`` of (17) after L, shape ``(..., n_steps, p + 3)``; in a batch with
            several ``p`` it is padded to ``p_max + 3`` with zeros.
        V: Lyapunov function (24) from the true theta; NaN for a draw whose plant is not of the form
            (6) for its ``p`` (``d > p``).
        projected: whether L changed the RLS estimate at step k.
    """

    x: np.ndarray
    u: np.ndarray
    eta: np.ndarray
    eta_hat: np.ndarray
    theta_hat: np.ndarray
    V: np.ndarray
    projected: np.ndarray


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


def build_draws(plant: DiscretePlant, config: RegulatorConfig, x0, *, n: int | None = None,
                history_length: int | None = None):
    """Checked, padded per-draw arrays: ``(DrawParams, Start, history_length, batch)``.

    ``batch`` is ``None`` when every input is a scalar (one draw). By default vectors are padded to
    ``n = p_max + 3`` and the plant keeps ``max d + 2`` past inputs; a sweep fixes both for every chunk,
    so that one compiled kernel serves them all.
    """
    fields = check_plant(plant)
    fields["x0"] = _validate.as_float_array("x0", x0)
    batch = _validate.batch_size({**fields, **config.per_draw_fields()})
    n_draws = batch or 1
    settings = config.padded_arrays(n_draws, n)
    draws = {name: np.broadcast_to(value, (n_draws,)) for name, value in fields.items()}
    n = settings["mask"].shape[1]
    needed = int(np.max(draws["d"])) + 2
    if history_length is None:
        history_length = needed
    elif history_length < needed:
        raise ValueError(f"history_length = {history_length} cannot hold the inputs of d = {needed - 2}")
    theta_true = _true_thetas(draws["phi"], draws["gamma1"], draws["gamma2"], draws["d"], n)
    params = kernel.DrawParams(
        phi=draws["phi"],
        gamma1=draws["gamma1"],
        gamma2=draws["gamma2"],
        d=draws["d"],
        mask=settings["mask"],
        phi_min=settings["phi_min"],
        gamma_min=settings["gamma_min"],
        k0=settings["k0"],
        theta_true=theta_true,
        representable=reg.representable(draws["gamma2"], draws["d"], settings["p"]),
    )
    start = kernel.Start(
        x0=draws["x0"], P0=settings["P0"], P0_inv=settings["P0_inv"], theta0=settings["theta0"],
        factors0=_initial_factors(config, settings["P0"]) if config.rls == "ud" else (),
    )
    return params, start, history_length, batch


def _initial_factors(config: RegulatorConfig, P0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(U0, d0)`` of the padded ``P0`` for rls="ud": a scalar P0 is diagonal (``U0 = I``); a matrix P0
    is the same for every draw (it needs a single p), so it is factorized once."""
    n_draws, n = P0.shape[:2]
    if np.ndim(config.P0) <= 1:
        return np.broadcast_to(np.eye(n), P0.shape), np.ascontiguousarray(np.diagonal(P0, axis1=1, axis2=2))
    U0, d0 = rls_factored.factors_from_covariance(P0[0])
    return np.broadcast_to(U0, P0.shape), np.broadcast_to(d0, (n_draws, n))


# Compiled once per shape: un-jitted, the vmap re-traced on every sweep chunk (a tenth of a sweep's time).
_true_thetas = jax.jit(jax.vmap(reg.true_theta, in_axes=(0, 0, 0, 0, None)), static_argnums=4)


def simulate(plant: DiscretePlant, config: RegulatorConfig, x0, n_steps: int) -> Trajectory:
    """Run the adaptive regulator on a plant (or a batch of plants) for ``n_steps`` steps.

    Args:
        plant: the sampled plant (5), from ``discretize`` or given directly. Its ``d`` may exceed
            ``config.p``: the run then shows a plant the regulator's model cannot describe.
        config: regulator settings (its ``projection`` and ``rls`` choose the kernel).
        x0: initial state, finite.
        n_steps: horizon, a whole number ``>= 1``.

    Returns:
        A ``Trajectory`` of numpy arrays of shape ``(n_steps,)`` for one draw, or ``(B, n_steps)`` when the
        plant's fields, ``x0`` or the config's settings are 1-D arrays of ``B`` draws (scalars broadcast).
        Draws with different ``p`` are padded to the largest and share one compiled kernel. A diverging
        run is returned as it is (huge, infinite or NaN values), not raised.

    Raises:
        ValueError: any input out of range, before anything is computed.
    """
    steps = _validate.non_negative_int("n_steps", n_steps)
    if steps.ndim != 0 or int(steps) < 1:
        raise ValueError(f"n_steps must be a whole number >= 1, got {n_steps!r}")
    params, start, history_length, batch = build_draws(plant, config, x0)
    with np.errstate(all="ignore"):
        info = jax.device_get(
            kernel.rollout_batch(params, start, n_steps=int(steps), history_length=history_length,
                                 options=config.options)
        )
    if batch is None:
        info = jax.tree.map(lambda a: a[0], info)
    return Trajectory(
        x=info.x, u=info.u, eta=info.eta, eta_hat=info.eta_hat, theta_hat=info.theta_hat, V=info.V,
        projected=info.projected,
    )
