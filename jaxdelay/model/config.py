"""Regulator settings, checked once when they are made, and their padded per-draw arrays."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from jaxdelay import _validate
from jaxdelay.model.plant import zoh
from jaxdelay.options import Options

__all__ = [
    "PAPER_THETA0_PHI",
    "PAPER_THETA0_PSI",
    "NominalTheta0",
    "RegulatorConfig",
    "check_nominal",
    "padded_settings",
    "scalar_covariance",
]

# The paper's initial estimate (Section 4): phi_hat_0 = 0.1 and every psi_hat_0 = 0.4.
PAPER_THETA0_PHI = 0.1
PAPER_THETA0_PSI = 0.4


def check_nominal(a, b, T, where: str = "theta0") -> tuple[float, float, float, float, float]:
    """``(a, b, T, phi, gamma)`` of a nominal plant ``xdot = a x + b u`` sampled with period ``T``, checked.

    ``phi = exp(a T)`` and ``gamma = gamma1 + gamma2`` by exact ZOH with no delay (``jaxdelay.model.plant.zoh``
    with ``tau = 0``: ``gamma2 = 0``). ``a`` must be finite, ``b > 0`` and ``T > 0``, and both must fit float64;
    a ``ValueError`` names ``{where}.a`` (``.b``, ``.T``) otherwise. ``b > 0`` because L (21)-(22) keeps every
    ``psi_hat_j >= 0``: the sign of the gain is what the regulator is told (Assumption 3), so a nominal model
    of the other sign contradicts it.
    """
    values = {}
    for name, value, what in (("a", a, "a finite real number"), ("b", b, "> 0"), ("T", T, "> 0")):
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise ValueError(f"{where}.{name} must be {what}, got {value!r}")
        values[name] = float(value)
        if not math.isfinite(values[name]) or (name != "a" and not values[name] > 0):
            raise ValueError(f"{where}.{name} must be {what}, got {value!r}")
    a, b, T = values["a"], values["b"], values["T"]
    if a * T >= 709.0:
        raise ValueError(f"{where}.a: a * T = {a * T} overflows phi = exp(a T) (need a * T < 709)")
    with np.errstate(over="ignore"):  # an overflow is reported below, naming the field
        plant = zoh(a, b, 0.0, T, xp=np)  # on the host: a spec or config is built before JAX's devices are chosen
    phi, gamma = float(plant.phi), float(plant.gamma1) + float(plant.gamma2)
    if not math.isfinite(gamma):
        raise ValueError(f"{where}.b = {b!r}: the nominal gamma1 + gamma2 overflows float64")
    return a, b, T, phi, gamma


@dataclass(frozen=True)
class NominalTheta0:
    """An initial estimate from a nominal plant ``xdot = a x + b u`` sampled with period ``T`` (no delay):
    ``phi_hat_0 = exp(a T)`` and the nominal ``gamma1 + gamma2`` (exact ZOH, ``jaxdelay.model.plant.zoh`` with
    ``tau = 0``) spread evenly over the ``p + 2`` entries ``psi_hat_0 .. psi_hat_{p+1}``, as (22) spreads
    ``gamma_min``: the delay is unknown, so no entry is preferred. Built for each draw's own ``p``.

    The paper's ``[0.1, 0.4, ..., 0.4]`` (``theta0=None``) fits its own example's scale (phi = 1.05,
    gamma1 + gamma2 = 2.1, p = 5: psi summing to 2.8); elsewhere it can be far off (at T = 20 ms and p = 17 the
    psi entries sum to 7.6 where ``b T`` is about 0.1). A nominal model puts the start where the plant is.

    Attributes:
        a: nominal ``a`` (finite).
        b: nominal ``b``, ``> 0`` (``check_nominal``).
        T: the sampling period of the loop, ``> 0``.
        phi: ``phi_hat_0 = exp(a T)`` (derived).
        gamma: the nominal ``gamma1 + gamma2 = b int_0^T exp(a s) ds`` (derived); each ``psi_hat_0`` entry is
            ``gamma / (p + 2)``.
    """

    a: float
    b: float
    T: float
    phi: float = field(init=False)
    gamma: float = field(init=False)

    def __post_init__(self):
        for name, value in zip(("a", "b", "T", "phi", "gamma"), check_nominal(self.a, self.b, self.T), strict=True):
            object.__setattr__(self, name, value)


@dataclass(frozen=True)
class RegulatorConfig:
    """Settings of the adaptive regulator (15), (17)-(22).

    Each scalar setting is one value for every draw or a 1-D array with one value per draw.

    Attributes:
        p: delay bound in steps (Assumption 1), a whole number ``>= 0``; the parameter vector has
            ``p + 3`` entries.
        phi_min: lower bound on ``phi`` (Assumption 2) used by L (19), ``> 0``.
        gamma_min: lower bound on ``gamma1 + gamma2`` (Assumption 3) used by L (22), ``> 0``.
        P0: initial covariance of (18): a scalar ``> 0`` (meaning ``P0 * I``), one such scalar per
            draw, or a symmetric positive-definite ``(p + 3, p + 3)`` matrix (single ``p`` only).
        theta0: initial estimate ``[phi_hat_0, psi_hat_0 .. psi_hat_{p+1}]``, finite, length ``p + 3``
            (single ``p`` only); ``None`` means the paper's ``[0.1, 0.4, ..., 0.4]``, which fits the paper's
            example's scale only; a ``NominalTheta0(a, b, T)`` builds it from a nominal plant for each draw's p.
        k0: the step up to which adaptation is held (17)-(18), a whole number ``>= 0``.
        projection: ``"paper"`` (default): L as the paper writes it, (19), (21), (22), clipping each
            component; ``"metric"``: the projection onto the same feasible set in the ``P_k^-1`` metric, which
            makes (27) true so that V (24) cannot rise (beyond the paper; ``jaxdelay.model.metric_projection``).
        rls: ``"covariance"`` (default): (18) as written; ``"ud"``: Bierman's U-D factorized form, equal in
            exact arithmetic and positive definite by construction (``jaxdelay.model.rls_ud``).
        project_theta0: ``True`` (default): the regulator starts from ``L[theta0]``; ``False``: from ``theta0``
            itself, L acting only for ``k > k0`` as (17) writes it (``jaxdelay.options.Options``).
        initial_gain: ``"entries"`` (default) or ``"total"``: how the 3-parameter controllers read theta0
            (``jaxdelay.options.INITIAL_GAINS``); the paper's regulator does not read it.

    ``projection``, ``rls``, ``project_theta0`` and ``initial_gain`` are one choice for every draw: each
    combination compiles its own kernel.
    """

    p: object
    phi_min: object
    gamma_min: object
    P0: object = 5.0
    theta0: object = None
    k0: object = 0
    projection: str = "paper"
    rls: str = "covariance"
    project_theta0: bool = True
    initial_gain: str = "entries"

    def __post_init__(self):
        _ = self.options  # checks the static choices
        p = _validate.non_negative_int("p", self.p)
        fields = {
            "p": p,
            "phi_min": _validate.positive("phi_min", self.phi_min),
            "gamma_min": _validate.positive("gamma_min", self.gamma_min),
            "k0": _validate.non_negative_int("k0", self.k0),
        }
        single_p = int(p) if p.ndim == 0 else None
        P0 = _validate.as_float_array("P0", self.P0)
        if P0.ndim <= 1:
            fields["P0"] = _validate.positive("P0", P0)
        else:
            _check_covariance(P0, single_p)
        _validate.batch_size(fields)
        if self.theta0 is not None and not isinstance(self.theta0, NominalTheta0):
            theta0 = _validate.as_float_array("theta0", self.theta0)
            if single_p is None:
                raise ValueError("theta0 as a vector needs a single p (got one p per draw); use theta0=None")
            if theta0.shape != (single_p + 3,):
                raise ValueError(f"theta0 must have length p + 3 = {single_p + 3}, got shape {theta0.shape}")
        for name, value in (("p", p), ("k0", fields["k0"])):
            object.__setattr__(self, name, value if value.ndim else int(value))

    @property
    def options(self) -> Options:
        """The static kernel choices of this config."""
        return Options(
            projection=self.projection,
            rls=self.rls,
            project_theta0=self.project_theta0,
            initial_gain=self.initial_gain,
        )

    def per_draw_fields(self) -> dict[str, np.ndarray]:
        """The settings that may hold one value per draw, by name, as arrays (for batch-size checks)."""
        fields = {f"config.{name}": np.asarray(getattr(self, name)) for name in ("p", "phi_min", "gamma_min", "k0")}
        if np.ndim(self.P0) <= 1:
            fields["config.P0"] = np.asarray(self.P0)
        return fields

    @property
    def p_max(self) -> int:
        """The largest delay bound among the draws: vectors are padded to ``p_max + 3``."""
        return int(np.max(self.p))

    def padded_arrays(self, n_draws: int, n: int | None = None) -> dict[str, np.ndarray]:
        """Per-draw settings as float64/int64 arrays, vectors padded to ``n`` (default ``p_max + 3``);
        see ``padded_settings``."""
        if n is None:
            n = self.p_max + 3
        elif n < self.p_max + 3:
            raise ValueError(f"padded length n = {n} is shorter than p_max + 3 = {self.p_max + 3}")
        return padded_settings(
            n_draws,
            n,
            p=self.p,
            phi_min=self.phi_min,
            gamma_min=self.gamma_min,
            P0=self.P0,
            k0=self.k0,
            theta0=self.theta0,
        )


def padded_settings(n_draws: int, n: int, *, p, phi_min, gamma_min, P0, k0, theta0=None) -> dict[str, np.ndarray]:
    """Per-draw regulator settings as float64/int64 arrays, vectors padded to ``n``, from checked values.

    Each scalar setting is one value or one per draw; ``P0`` a scalar, one scalar per draw, or a matrix
    (one ``p`` for every draw); ``theta0`` ``None`` (the paper's ``[0.1, 0.4, ..., 0.4]``), a
    ``NominalTheta0`` (its vector for each draw's ``p``) or one vector.
    No checks here: ``RegulatorConfig`` and the sweep spec have made them.

    Returns ``p, phi_min, gamma_min, k0`` of shape ``(n_draws,)``, ``mask`` and ``theta0`` of shape
    ``(n_draws, n)``, and ``P0`` and its exactly symmetric inverse ``P0_inv`` (for V (24)) of shape
    ``(n_draws, n, n)``: a scalar P0 is inverted entry by entry, a matrix once, not once per draw.
    Padded entries of ``mask`` and ``theta0`` are 0 and the padded block of ``P0`` is the identity (any
    positive-definite block would do: the regressor is zero there, so that block never changes).
    """
    p = np.broadcast_to(p, (n_draws,)).astype(np.int64)
    index = np.arange(n)
    mask = (index[None, :] < (p[:, None] + 3)).astype(np.float64)
    if theta0 is None:
        theta0 = np.where(index == 0, PAPER_THETA0_PHI, PAPER_THETA0_PSI)[None, :] * mask
    elif isinstance(theta0, NominalTheta0):
        theta0 = np.where(index == 0, theta0.phi, (theta0.gamma / (p + 2))[:, None]) * mask
    else:
        theta0 = np.asarray(theta0, dtype=np.float64)
        theta0 = np.broadcast_to(np.pad(theta0, (0, n - theta0.size)), (n_draws, n))
    P0 = np.asarray(P0, dtype=np.float64)
    if P0.ndim <= 1:
        P0, P0_inv = scalar_covariance(np.broadcast_to(P0, (n_draws,)), mask)
    else:
        block = np.eye(n)
        # Symmetric to rounding was checked; the kernel needs it exactly (it reads P along either axis).
        block[: P0.shape[0], : P0.shape[0]] = (P0 + P0.T) / 2
        inverse = np.linalg.inv(block)  # one matrix for every draw (a matrix P0 needs a single p)
        P0 = np.broadcast_to(block, (n_draws, n, n))
        P0_inv = np.broadcast_to((inverse + inverse.T) / 2, (n_draws, n, n))
    return {
        "p": p,
        "phi_min": np.broadcast_to(np.asarray(phi_min, dtype=np.float64), (n_draws,)),
        "gamma_min": np.broadcast_to(np.asarray(gamma_min, dtype=np.float64), (n_draws,)),
        "k0": np.broadcast_to(np.asarray(k0, dtype=np.int64), (n_draws,)),
        "mask": mask,
        "theta0": np.ascontiguousarray(theta0),
        "P0": np.ascontiguousarray(P0),
        "P0_inv": np.ascontiguousarray(P0_inv),
    }


def scalar_covariance(P0, mask, xp=np):
    """``P0 I`` on each draw's own block and the identity on the padding, and its inverse, for one scalar
    ``P0`` per draw (shape ``(B,)``, ``mask`` ``(B, n)``): ``(P0, P0_inv)`` of shape ``(B, n, n)``.

    ``xp`` is ``numpy`` (``padded_settings``, on the host) or ``jax.numpy`` (traceable and differentiable in
    ``P0``: the worst-case search, ``jaxdelay.loop.inputs.with_values``); both give the same bits, since every
    entry is ``P0`` times 1 or 0, or one correctly rounded division.
    """
    scale = xp.where(mask > 0, P0[:, None], 1.0)
    eye = xp.eye(mask.shape[1])[None]
    return scale[:, :, None] * eye, (1.0 / scale)[:, :, None] * eye


def _check_covariance(P0: np.ndarray, single_p: int | None) -> None:
    """A matrix P0 must be (p + 3) x (p + 3), symmetric and positive definite."""
    if single_p is None:
        raise ValueError("P0 as a matrix needs a single p (got one p per draw); give a scalar P0 instead")
    n = single_p + 3
    if P0.shape != (n, n):
        raise ValueError(f"P0 must be a scalar or a ({n}, {n}) matrix for p = {single_p}, got shape {P0.shape}")
    if not np.allclose(P0, P0.T, rtol=1e-12, atol=0.0):
        raise ValueError("P0 must be symmetric")
    try:
        np.linalg.cholesky(P0)
    except np.linalg.LinAlgError as err:
        raise ValueError("P0 must be positive definite (its Cholesky factorization failed)") from err
