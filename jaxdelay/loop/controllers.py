"""The built-in controllers that close the loop around the plant (5), through the public protocol.

Each is a ``jaxdelay.protocol.Controller`` (its module docstring is the protocol): ``init(known, options)`` and
``step(known, options, state, x, k, u_past)``, told only what ``Known`` holds (the oracle also ``known.truth``).
They are written batch-last like ``jaxdelay.model.regulator`` (index leading axes only, sum with
``ordered_dot``; no ``jnp.linalg``) and declare ``batch_last=True``, so the kernel calls them on whole blocks of
draws; a user's controller is written for one draw and mapped by the kernel. Their options are the
``[regulator]`` keys of ``jaxdelay.options.Options`` each declares (``jaxdelay.options.CONTROLLER_OPTIONS``),
and for ``adaptive_predictor`` and ``switching`` their own ``[controller]`` options (``PREDICTOR_OPTIONS``,
``SWITCHING_OPTIONS``).

``paper``
    The paper's regulator ((8), (17)-(18) with L, (13), (9), (15)), ``regulator_step``.
``oracle``
    Knows ``phi, gamma1, gamma2, d`` at step 0. Artstein's reduction (1)-(3) for the discrete plant:
    ``z_k = x_{k+d+1}`` predicted from ``x_k`` and the past inputs with ``u_k = 0``, and
    ``u_k = -phi z_k / (phi gamma1 + gamma2)``, which is (15) with the true beta_0 of (20): deadbeat on
    the delay-free state eta of (8), eta_{k+1} = 0. From a zero input history it applies one nonzero
    input ``u_0`` and ``x_k = 0`` for every ``k >= d + 2`` (exact arithmetic). It does not cancel the
    sampled zero ``-gamma2 / gamma1`` (a deadbeat law on ``x_{k+d+1}`` alone would, and its input grows
    like ``(-gamma2/gamma1)^k`` on the paper's plant (45)). It is the lower bound on settling time; it
    tracks neither drift nor a delay change.
``fixed_delay_rls``
    Certainty equivalence with a guessed delay ``d_hat``: RLS (17)-(18) without L on the 3 parameters of
    ``x_{k+1} = phi x_k + gamma1 u_{k-d_hat} + gamma2 u_{k-d_hat-1}`` (in either form of (18)), and the
    oracle's law with the estimates. Its guards use only what the paper's regulator is told:
    ``phi_hat >= phi_min`` ((19), Assumption 2) and a denominator ``phi_hat gamma1_hat + gamma2_hat >=
    min(phi_min, 1) gamma_min``, the smallest value Assumptions 2-3 allow for nonnegative gains (the sign
    knowledge L (21) uses). ``projected`` in its output means a guard acted. Its initial estimate is the
    paper's theta0 entries ``[phi, psi_{d_hat}, psi_{d_hat+1}]`` (its phi guarded unless
    ``project_theta0 = False``), or with ``initial_gain = "total"`` ``[phi, S/2, S/2]``, ``S`` the sum of
    theta0's psi entries (the same initial gain as the paper's regulator; every 3-parameter controller reads
    theta0 so), its covariance ``P0 I_3``, and it adapts for ``k > k0``, as the paper's regulator does.

``multi_model``
    The classical alternative when the delay is unknown: a bank of ``p + 1`` known-delay estimators, the
    3-parameter RLS of ``fixed_delay_rls`` with ``d_hat = 0 .. p``, all fed the applied input; at each step
    the certainty-equivalent law of one of them is applied: the one whose exponentially weighted a priori
    prediction error ``J_j = lambda J_j + e_j^2`` is smallest, switching only when another model's index is
    smaller by the hysteresis factor ``(1 + h) J_j < J_i`` (``Options.forgetting`` lambda, default
    ``jaxdelay.options.MULTI_MODEL_FORGETTING`` = 0.9, and ``Options.hysteresis`` h, default
    ``MULTI_MODEL_HYSTERESIS`` = 0.1: choices of this package, a spec's ``regulator.forgetting`` and
    ``regulator.hysteresis``). Multiple-model adaptive control with
    switching in the sense of Narendra & Balakrishnan (IEEE TAC 1997) and Morse's supervisory control; it
    starts with the model that assumes the bound, ``d_hat = p``. The (18) is the covariance form.
``adaptive_predictor``
    The discrete adaptive predictor (an adaptive Smith predictor / posicast controller) with a designer's
    closed-loop pole, told ``d_hat``: ``fixed_delay_rls``'s estimator, with an RLS forgetting factor, and its
    prediction ``z_k`` of ``x_{k+d_hat+1}`` (``u_k = 0``), whose delay-free loop is
    ``z_{k+1} = phi z_k + (phi gamma1 + gamma2) u_k``; the law places its pole at ``pole`` instead of 0:
    ``u_k = (pole - phi_hat) z_k / max(phi_hat gamma1_hat + gamma2_hat, min(phi_min, 1) gamma_min)``, so that
    after the delay the predicted state obeys ``z_{k+1} = pole z_k`` (``ADAPTIVE_PREDICTOR``'s docstring).
``switching``
    ``multi_model``'s bank with normalised prediction errors, a dwell time and a chosen initial model
    (``SWITCHING``'s docstring); its tuning is its own ``[controller]`` options.

Their ``Report``: ``eta``/``eta_hat`` are (8)/(9) for ``paper`` and the predicted state ``z_k`` for the others;
``theta_hat`` is an estimate in the coordinates of (6) (the oracle's is the true theta; ``fixed_delay_rls``
places its 3 estimates at ``phi``, ``psi_{d_hat}``, ``psi_{d_hat+1}``), so ``final_theta_error`` compares like
with like. V (24) is the paper's regulator's alone (its ``lyapunov``): the others' Lyapunov metrics are -1 / 0
(``jaxdelay.loop.accumulate``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxdelay.loop.batching import gather
from jaxdelay.loop.state import FixedDelayState, MultiModelState, RegulatorState, SwitchingState
from jaxdelay.model import regulator as reg
from jaxdelay.model import rls_ud
from jaxdelay.model.metric_projection import no_working_set, project_metric
from jaxdelay.options import CONTROLLER_OPTIONS
from jaxdelay.protocol import Controller, Report

__all__ = [
    "ADAPTIVE_PREDICTOR",
    "FIXED_DELAY_RLS",
    "MULTI_MODEL",
    "ORACLE",
    "PAPER",
    "SWITCHING",
    "covariance",
    "predict",
    "regulator_init",
    "regulator_step",
]


# --- the projection L and the form of (18), by jaxdelay.options name ----------------------------------


def _project_paper(theta, P, known, working):
    del P  # the paper's L looks at theta only (and jit drops an unused P_k, as for rls="ud")
    return (*reg.project(theta, known.phi_min, known.gamma_min, known.mask), working)


def _project_metric(theta, P, known, working):
    return project_metric(theta, P, known.phi_min, known.gamma_min, known.mask, working)


#: ``Options.projection`` -> ``(theta, P_k, known, working) -> (L[theta], whether L changed theta, working)``;
#: ``working`` is what the projection carries from step to step (the metric projection's warm start), None for
#: the paper's L.
_PROJECTIONS = {"paper": _project_paper, "metric": _project_metric}


def _covariance_update(theta, P, zeta_prev, eta):
    return reg.rls_update(theta, P, zeta_prev, eta)  # looked up per call, so a patched regulator takes effect


def _ud_update(theta, factors, zeta_prev, eta):
    theta, U, d = rls_ud.rls_update(theta, *factors, zeta_prev, eta)
    return theta, (U, d)


#: ``Options.rls`` -> ``(theta_hat_{k-1}, state_{k-1}, zeta_{k-1}, eta_k) -> (theta_hat_{k-1} + P_k zeta eta,
#: state_k)``. The U-D state is the pair ``(U, d)``; ``P_k`` is reassembled from it only where something reads
#: it (the metric projection; jit drops it otherwise).
_RLS_UPDATES = {"covariance": _covariance_update, "ud": _ud_update}


def covariance(P, rls: str):
    """``P_k`` from the state of (18) in form ``rls``: itself, or ``U diag(d) U'`` from the U-D factors."""
    return rls_ud.covariance(*P) if rls == "ud" else P


def _where(condition, new, old):
    """``new`` where ``condition``, else ``old``, for every leaf of a pytree (P or its U-D factors)."""
    return jax.tree.map(lambda a, b: jnp.where(condition, a, b), new, old)


# --- paper ---------------------------------------------------------------------------------------------


def _theta0_in_step(options) -> bool:
    """Whether step 0 projects theta0 (the metric projection) instead of ``regulator_init``.

    The metric projection is a loop in several stages, and every place that calls it compiles its own copy of
    it: a second call in the init made a first sweep call at p = 10 compile about 2 s longer
    (``benchmarks/metric_projection.md``). Step 0 needs no call of its own: it does not adapt (``k0 >= 0``), and
    with ``zeta_{-1} = 0`` its update (17)-(18) returns ``theta_hat_{-1}`` and ``P_{-1}`` exactly (every
    correction is a product with ``zeta``). So the state holds theta0 itself and step 0's call of L projects it in
    P0's metric (for rls="ud", that of P0's factors). The paper's L is a few selects: it stays in the init."""
    return options.projection == "metric" and options.project_theta0


def regulator_init(known, options) -> RegulatorState:
    """The paper's regulator before step 0: theta_hat_0 = L[theta0] (the initial estimate obeys L too, in P0's
    metric for projection="metric"), or theta0 itself with ``options.project_theta0 = False`` ((17) read
    literally: L for k > k0 only).

    With the metric projection, theta0 is projected by step 0 (``_theta0_in_step``); until then the state holds
    theta0 and beta is zero (beta of an unprojected theta0 may not be finite, and step 0 reads beta only in
    (8), whose eta_0 it replaces by eta_hat_0: with ``zeta_{-1} = 0`` both are ``x_0``). It carries
    ``P_k^-1`` only where V (24) is recorded (``known.P0_inv`` given)."""
    theta_hat = known.theta0
    working = no_working_set(theta_hat) if options.projection == "metric" else None
    if _theta0_in_step(options):
        beta = jnp.zeros_like(theta_hat[1:])
    else:
        if options.project_theta0:
            theta_hat, _, working = _PROJECTIONS[options.projection](theta_hat, known.P0, known, working)
        beta = reg.betas(theta_hat)
    return RegulatorState(
        theta_hat=theta_hat,
        beta=beta,
        P=known.P0_factors if options.rls == "ud" else known.P0,
        P_inv=known.P0_inv,
        zeta=jnp.zeros_like(known.theta0),
        working=working,
    )


def _once(value, one):
    """``value / one`` for ``one == 1`` known only at run time: exactly ``value``, computed once.

    XLA fuses a cheap-looking producer into each of its consumers and recomputes it there; the scan's
    metrics read V (24) in three places, and each recomputed its n^2 quadratic form. A division is not
    duplicated that way (``jax.lax.optimization_barrier``, as ``regulator.materialize`` uses, did not stop
    it here). Measured at p = 5, 256 draws: about 15 % more draw-steps per second.
    """
    return value / one


def regulator_step(known, options, state: RegulatorState, x, k, u_past=None):
    """Steps 1-4 of the loop at step k: adapt (17)-(18) with eta (8), then beta (13), eta_hat (9) and u (15).

    The paper's ``Controller.step``: ``(state_k, u_k, Report)``. Its ``zeta`` holds its own p + 2 past inputs
    (``u_past`` is not read)."""
    del u_past
    eta = reg.state_substitution(x, state.beta, state.zeta)  # (8), with beta_hat_{k-1}
    theta_rls, P_rls = _RLS_UPDATES[options.rls](state.theta_hat, state.P, state.zeta, eta)
    # L of (17) acts after (18): the metric projection measures distance in P_k^-1, as (27) does.
    theta_projected, projected, working = _PROJECTIONS[options.projection](
        theta_rls, covariance(P_rls, options.rls), known, state.working
    )
    adapt = k > known.k0  # (17)-(18): estimates are held for k <= k0
    held, held_working = state.theta_hat, state.working
    if in_step := _theta0_in_step(options):
        # theta_hat_0 = L[theta0]: at step 0 L has just projected theta0 (theta_rls is theta0, P_k is P0).
        first = k == 0
        held = jnp.where(first, theta_projected, held)
        held_working = jnp.where(first, working, held_working)
    theta_hat = jnp.where(adapt, theta_projected, held)
    P = _where(adapt, P_rls, state.P)
    working = _where(adapt, working, held_working)
    P_inv = state.P_inv
    if P_inv is not None:
        # (18) inverted: P_k^-1 = P_{k-1}^-1 + zeta zeta' when adapting (adding 0 leaves it exactly as it was).
        zeta_adapt = jnp.where(adapt, state.zeta, 0.0)
        P_inv = P_inv + reg.outer(zeta_adapt, zeta_adapt)
    beta = reg.betas(theta_hat)
    eta_hat = reg.state_substitution(x, beta, state.zeta)  # (9), with beta_hat_k
    u = reg.control(theta_hat, beta, eta_hat)
    zeta = reg.regressor(x, u, state.zeta, known.mask)
    if in_step:
        eta = jnp.where(first, eta_hat, eta)  # eta_0 of (8) with beta_hat_0 of L[theta0], as eta_hat_0 is
    new_state = RegulatorState(theta_hat=theta_hat, beta=beta, P=P, P_inv=P_inv, zeta=zeta, working=working)
    return new_state, u, Report(theta_hat=theta_hat, projected=projected & adapt, eta=eta, eta_hat=eta_hat)


def regulator_lyapunov(known, truth, state: RegulatorState):
    """V_k of (24) after step k, from the true theta, theta_hat_k and ``P_k^-1``; NaN where the plant is not
    representable (``d > p``: there is no true theta of (6))."""
    # V from P_k^-1 just written, so the old P_{k-1}^-1 has one reader and is updated in place (reading the old
    # one for V made the scan copy it every step: measured 1.13-1.28x at p = 5-20).
    V = _once(reg.lyapunov(truth.theta_true, state.theta_hat, state.P_inv), known.mask[0])
    return jnp.where(truth.representable, V, jnp.nan)


# --- the predictor shared by oracle and fixed_delay_rls ------------------------------------------------


def predict(phi, gamma1, gamma2, d, x, u_past):
    """``z_k``: ``x_{k+d+1}`` of (5) with delay ``d`` if ``u_k = 0``, from ``x_k`` and ``u_past = [u_{k-1}, ...]``.

    Unrolling (5) d + 1 steps: ``z_k = phi^{d+1} x_k + sum_{i >= 1} c_i u_{k-i}`` with
    ``c_i = phi^i gamma1 [i <= d] + phi^{i-1} gamma2 [i <= d + 1]`` (and ``x_{k+d+1} = z_k + gamma1 u_k``).
    ``z_k = phi^{d+1} eta_k`` of (8) with the true beta of (13); written this way it divides by nothing.
    """
    power = jnp.ones_like(x)  # phi^{i-1} in the loop
    lead = jnp.zeros_like(x)  # phi^{d+1}
    terms = []
    for i in range(1, u_past.shape[0] + 1):
        c = jnp.where(i <= d + 1, power * gamma2, 0.0)
        power = power * phi
        terms.append(jnp.where(i <= d, power * gamma1, 0.0) + c)
        lead = jnp.where(i == d + 1, power, lead)
    return lead * x + reg.ordered_dot(jnp.stack(terms), u_past)


def _shift(u, u_past):
    """``[u_k, u_{k-1}, ...]`` from ``u_k`` and ``[u_{k-1}, ...]``, keeping the length."""
    return jnp.concatenate([u[None], u_past[:-1]])


def _theta_coordinates(phi, gamma1, gamma2, d, mask):
    """``[phi, psi_0, ...]`` of (6)-(7) for a model with delay ``d``, batch-last, masked to the draw's p + 3."""
    index = jnp.arange(mask.shape[0] - 1).reshape(-1, *([1] * jnp.ndim(d)))
    psi = jnp.where(index == d, gamma1, 0.0) + jnp.where(index == d + 1, gamma2, 0.0)
    return mask * jnp.concatenate([jnp.asarray(phi)[None], psi])


# --- oracle --------------------------------------------------------------------------------------------


def _oracle_init(known, options):
    del known, options
    return ()  # it keeps nothing: the true plant and its past commands are all it reads


def _oracle_step(known, options, state, x, k, u_past):
    del options, k
    t = known.truth
    z = predict(t.phi, t.gamma1, t.gamma2, t.d, x, u_past)
    u = -t.phi * z / (t.phi * t.gamma1 + t.gamma2)  # (15) with the true beta_0 (20)
    return state, u, Report(theta_hat=t.theta_true, projected=jnp.zeros_like(z) != 0, eta=z, eta_hat=z)


# --- fixed_delay_rls -----------------------------------------------------------------------------------


def _fixed_init(known, options):
    return _one_model_init(known, options, options.rls)


def _initial_gains(theta0, initial_gain: str, delays):
    """A 3-parameter model's initial ``(gamma1_hat, gamma2_hat)`` for assumed delays ``delays``
    (``jaxdelay.options.INITIAL_GAINS``): theta0's entries ``psi_{d_hat}, psi_{d_hat+1}``, or each half the
    sum of its psi entries (padded with zeros past the draw's ``p + 2``), the paper's regulator's initial gain."""
    if initial_gain == "total":
        half = 0.5 * jnp.sum(theta0[1:], axis=0)
        return half + jnp.zeros_like(delays, half.dtype), half + jnp.zeros_like(delays, half.dtype)
    return gather(theta0, delays + 1), gather(theta0, delays + 2)


def _one_model_init(known, options, rls: str):
    zero = jnp.zeros_like(known.phi_min)  # one per draw of the block
    theta0 = known.theta0
    guess = jnp.stack([theta0[0], *_initial_gains(theta0, options.initial_gain, known.d_hat)])
    theta = guess
    if options.project_theta0:  # (19), as L acts on the paper's regulator's theta0
        theta = jnp.concatenate([jnp.maximum(guess[0], known.phi_min)[None], guess[1:]])  # no scatter: jaxdelay._xla
    # A scalar P0 (every sweep's) is P0 I on the draw's block; of a matrix P0 only the (0, 0) entry is used.
    batch_axes = (1,) * zero.ndim
    if rls == "ud":
        P = (jnp.eye(3).reshape(3, 3, *batch_axes) + zero, known.P0[0, 0] * jnp.ones((3, *zero.shape)))
    else:
        P = known.P0[0, 0] * jnp.eye(3).reshape(3, 3, *batch_axes)
    return FixedDelayState(theta=theta, P=P, regressor=jnp.zeros_like(guess))


def _forgetting_update(forgetting: float):
    """(17)-(18) with a forgetting factor ``lambda`` (covariance form): ``P_k = (P - P z z' P / (lambda + z' P
    z)) / lambda`` and ``theta_k = theta + P z e / (lambda + z' P z)``; for ``lambda = 1``, ``rls_update``'s
    arithmetic exactly."""

    def update(theta, P, zeta_prev, error):
        P_zeta = reg.materialize(reg.ordered_dot(P, zeta_prev))
        denominator = reg.materialize(forgetting + reg.ordered_dot(zeta_prev, P_zeta))
        scaled = P_zeta / jnp.sqrt(denominator)
        return theta + (P_zeta / denominator) * error, (P - reg.outer(scaled, scaled)) / forgetting

    return update


def _estimate(known, rls: str, theta, P, regressor, x_seen, k, forgetting: float = 1.0):
    """One step of the 3-parameter estimator of ``fixed_delay_rls``: (17) without L and (18) on the a priori
    prediction error, ``phi_hat`` guarded at ``phi_min``, held for ``k <= k0``; with ``forgetting < 1`` (a
    static float; the covariance form only) RLS with that forgetting factor.

    Returns ``(theta_k, P_k, error, phi guard acted)``."""
    error = x_seen - reg.ordered_dot(theta, regressor)  # prediction error of the 3-parameter model
    update = _RLS_UPDATES[rls] if forgetting == 1.0 else _forgetting_update(forgetting)
    theta_rls, P_rls = update(theta, P, regressor, error)  # (17) w/o L, (18) in form rls
    adapt = k > known.k0
    phi_hat = jnp.maximum(theta_rls[0], known.phi_min)
    guarded_phi = phi_hat != theta_rls[0]
    theta_new = jnp.where(adapt, jnp.concatenate([phi_hat[None], theta_rls[1:]]), theta)
    return theta_new, _where(adapt, P_rls, P), error, adapt & guarded_phi


def _certainty_equivalent(known, theta, d_hat, x_seen, u_past, pole: float = 0.0):
    """The oracle's law with estimates ``theta = [phi, gamma1, gamma2]`` and delay ``d_hat``: ``(u, z, guard
    on the denominator acted)``. With a ``pole`` (a static float) the predicted loop ``z_{k+1} = phi z_k +
    (phi gamma1 + gamma2) u_k`` is placed at ``z_{k+1} = pole z_k`` instead of 0: ``u = (pole - phi) z / ..``."""
    phi_hat, g1_hat, g2_hat = theta[0], theta[1], theta[2]
    floor = jnp.minimum(known.phi_min, 1.0) * known.gamma_min
    denominator = phi_hat * g1_hat + g2_hat
    z = predict(phi_hat, g1_hat, g2_hat, d_hat, x_seen, u_past)
    gain = -phi_hat if pole == 0.0 else pole - phi_hat
    return gain * z / jnp.maximum(denominator, floor), z, denominator < floor


def _regressor(x_seen, history, d_hat):
    """``[x_k, u_{k-d_hat}, u_{k-d_hat-1}]`` from ``history = [u_k, u_{k-1}, ...]``."""
    return jnp.stack([x_seen, gather(history, d_hat), gather(history, d_hat + 1)])


def _fixed_step(known, options, state, x_seen, k, u_past):
    theta, P, _, guarded_phi = _estimate(known, options.rls, state.theta, state.P, state.regressor, x_seen, k)
    u, z, guarded_den = _certainty_equivalent(known, theta, known.d_hat, x_seen, u_past)
    history = _shift(u, u_past)
    report = Report(
        theta_hat=_theta_coordinates(theta[0], theta[1], theta[2], known.d_hat, known.mask),
        projected=guarded_phi | guarded_den,
        eta=z,
        eta_hat=z,
    )
    return FixedDelayState(theta=theta, P=P, regressor=_regressor(x_seen, history, known.d_hat)), u, report


# --- multi_model ---------------------------------------------------------------------------------------


def _delays(x, n_models):
    """``[0, 1, .., n_models - 1]`` as per-model delays of the batch shape of ``x``: shape ``(M, *x.shape)``."""
    return jnp.broadcast_to(jnp.arange(n_models).reshape(-1, *([1] * jnp.ndim(x))), (n_models, *jnp.shape(x)))


def _apply_model(known, theta, guarded_phi, active, delays, x_seen, u_past):
    """A bank's step once it has chosen model ``active``: that model's certainty-equivalent law, every model's
    next regressor (all are fed the applied input) and the ``Report`` of the chosen model. ``(u, regressor,
    report)``."""
    chosen = jnp.stack([gather(theta[:, i], active) for i in range(3)])
    u, z, guarded_den = _certainty_equivalent(known, chosen, active, x_seen, u_past)
    history = _shift(u, u_past)
    regressor = jax.vmap(lambda d: _regressor(x_seen, history, d))(delays)
    report = Report(
        theta_hat=_theta_coordinates(chosen[0], chosen[1], chosen[2], active, known.mask),
        projected=gather(guarded_phi, active) | guarded_den,
        eta=z,
        eta_hat=z,
    )
    return u, regressor, report


def _multi_init(known, options):
    zero = jnp.zeros_like(known.phi_min)  # one per draw of the block
    theta0 = known.theta0
    n_models = theta0.shape[0] - 2  # d_hat = 0 .. p_max
    d = _delays(zero, n_models)
    if options.initial_gain == "total":
        psi = jnp.stack(_initial_gains(theta0, "total", d), axis=1)
    else:  # model j starts from psi_j, psi_{j+1} of theta0
        psi = jnp.stack([theta0[1:-1], theta0[2:]], axis=1)
    phi = jnp.broadcast_to(theta0[0], d.shape)
    if options.project_theta0:
        phi = jnp.maximum(phi, known.phi_min)
    theta = jnp.concatenate([phi[:, None], psi], axis=1)  # (M, 3, ...)
    batch_axes = (1,) * zero.ndim
    P = jnp.broadcast_to(known.P0[0, 0] * jnp.eye(3).reshape(1, 3, 3, *batch_axes), (n_models, 3, 3, *zero.shape))
    p = jnp.sum(known.mask, axis=0).astype(d.dtype) - 3  # the draw's own bound
    return MultiModelState(
        theta=theta,
        P=P,
        regressor=jnp.zeros_like(theta),
        index=jnp.zeros((n_models, *zero.shape), zero.dtype),
        active=p,  # start with the model that assumes the bound, d_hat = p
    )


def _multi_step(known, options, state, x_seen, k, u_past):
    n_models = state.theta.shape[0]
    delays = _delays(x_seen, n_models)
    # The bank runs (18) in the covariance form (it has no rls option).
    bank = jax.vmap(lambda th, P, r: _estimate(known, "covariance", th, P, r, x_seen, k))
    theta, P, error, guarded_phi = bank(state.theta, state.P, state.regressor)
    p = jnp.sum(known.mask, axis=0).astype(delays.dtype) - 3
    index = options.forgetting * state.index + error * error
    ranked = jnp.where(delays <= p, index, jnp.inf)  # only the models d_hat = 0 .. p of this draw
    best = jnp.argmin(ranked, axis=0)
    current = gather(ranked, state.active)
    active = jnp.where((1.0 + options.hysteresis) * gather(ranked, best) < current, best, state.active)
    u, regressor, report = _apply_model(known, theta, guarded_phi, active, delays, x_seen, u_past)
    return MultiModelState(theta=theta, P=P, regressor=regressor, index=index, active=active), u, report


# --- adaptive_predictor --------------------------------------------------------------------------------

#: ``adaptive_predictor``'s options and defaults (its docstring).
PREDICTOR_OPTIONS = {"pole": 0.5, "forgetting": 1.0}


def _predictor_check(options):
    if not 0.0 <= options.pole < 1.0:
        raise ValueError(f"controller.pole must be a number in [0, 1) (the closed-loop pole), got {options.pole!r}")
    if not 0.0 < options.forgetting <= 1.0:
        raise ValueError(
            f"controller.forgetting must be a number in (0, 1] (the RLS forgetting factor), got {options.forgetting!r}"
        )


def _predictor_init(known, options):
    return _one_model_init(known, options, "covariance")


def _predictor_step(known, options, state, x_seen, k, u_past):
    theta, P, _, guarded_phi = _estimate(
        known, "covariance", state.theta, state.P, state.regressor, x_seen, k, options.forgetting
    )
    u, z, guarded_den = _certainty_equivalent(known, theta, known.d_hat, x_seen, u_past, options.pole)
    history = _shift(u, u_past)
    report = Report(
        theta_hat=_theta_coordinates(theta[0], theta[1], theta[2], known.d_hat, known.mask),
        projected=guarded_phi | guarded_den,
        eta=z,
        eta_hat=z,
    )
    return FixedDelayState(theta=theta, P=P, regressor=_regressor(x_seen, history, known.d_hat)), u, report


# --- switching -----------------------------------------------------------------------------------------

#: ``switching``'s options and defaults (its docstring).
SWITCHING_OPTIONS = {"forgetting": 0.9, "hysteresis": 0.1, "dwell": 5, "initial": "zero"}


def _switching_check(options):
    if not 0.0 < options.forgetting <= 1.0:
        raise ValueError(
            f"controller.forgetting must be a number in (0, 1] (the index's forgetting factor), got "
            f"{options.forgetting!r}"
        )
    if not 0.0 <= options.hysteresis < float("inf"):
        raise ValueError(f"controller.hysteresis must be a finite number >= 0, got {options.hysteresis!r}")
    if not options.dwell >= 1:
        raise ValueError(f"controller.dwell must be a whole number >= 1 (steps), got {options.dwell!r}")
    initial = options.initial
    if not (initial in ("p", "zero") or (isinstance(initial, int) and initial >= 0)):
        raise ValueError(f'controller.initial must be "p", "zero" or a whole number >= 0, got {initial!r}')


def _switching_init(known, options):
    bank = _multi_init(known, options)
    p = bank.active  # _multi_init starts at the draw's bound
    initial = options.initial
    active = p if initial == "p" else (jnp.zeros_like(p) if initial == "zero" else jnp.minimum(initial, p))
    return SwitchingState(
        theta=bank.theta, P=bank.P, regressor=bank.regressor, index=bank.index, active=active, held=p * 0
    )


def _switching_step(known, options, state, x_seen, k, u_past):
    n_models = state.theta.shape[0]
    delays = _delays(x_seen, n_models)
    bank = jax.vmap(lambda th, P, r: _estimate(known, "covariance", th, P, r, x_seen, k))
    theta, P, error, guarded_phi = bank(state.theta, state.P, state.regressor)
    # The a priori error normalised by its regressor r_j = [x_{k-1}, u_{k-1-j}, u_{k-2-j}]: e_j^2 / (1 + r'r).
    norm = jax.vmap(lambda r: 1.0 + reg.ordered_dot(r, r))(state.regressor)
    index = options.forgetting * state.index + error * error / norm
    p = jnp.sum(known.mask, axis=0).astype(delays.dtype) - 3
    ranked = jnp.where(delays <= p, index, jnp.inf)  # only the models d_hat = 0 .. p of this draw
    best = jnp.argmin(ranked, axis=0)
    better = (1.0 + options.hysteresis) * gather(ranked, best) < gather(ranked, state.active)
    switch = (state.held >= options.dwell) & better
    active = jnp.where(switch, best, state.active)
    held = jnp.where(switch, 0, state.held) + 1
    u, regressor, report = _apply_model(known, theta, guarded_phi, active, delays, x_seen, u_past)
    new_state = SwitchingState(theta=theta, P=P, regressor=regressor, index=index, active=active, held=held)
    return new_state, u, report


def _builtin(name: str, init, step, **declared) -> Controller:
    return Controller(
        name, init, step, regulator_options=CONTROLLER_OPTIONS[name], batch_last=True, estimate=True, **declared
    )


#: The paper's regulator: (8), (17)-(18) with L, (13), (9), (15), and V (24) for the Lyapunov metrics.
PAPER = _builtin("paper", regulator_init, regulator_step, past_inputs=False, lyapunov=regulator_lyapunov)
#: The known-plant lower bound (module docstring).
ORACLE = _builtin("oracle", _oracle_init, _oracle_step, oracle=True)
#: Certainty equivalence with an assumed delay d_hat.
FIXED_DELAY_RLS = _builtin("fixed_delay_rls", _fixed_init, _fixed_step, told=("d_hat",))
#: Switching among p + 1 known-delay estimators.
MULTI_MODEL = _builtin("multi_model", _multi_init, _multi_step)

#: The discrete adaptive predictor (adaptive Smith predictor / posicast) with a designer-chosen pole, told
#: ``d_hat`` (a spec's ``d_hat``: ``"p"``, the default, ``"d"`` or a whole number).
#:
#: Law, at step k: the 3-parameter RLS of ``fixed_delay_rls`` on ``x_{k+1} = phi x_k + gamma1 u_{k-d_hat} +
#: gamma2 u_{k-d_hat-1}``, with forgetting factor ``lambda``: a priori error ``e_k = x_k - theta' r`` with
#: ``r = [x_{k-1}, u_{k-1-d_hat}, u_{k-2-d_hat}]``, ``P_k = (P - P r r' P / (lambda + r' P r)) / lambda``,
#: ``theta_k = theta + P r e_k / (lambda + r' P r)``, then ``phi_hat >= phi_min`` (all for ``k > k0``; held
#: before). The prediction ``z_k = x_{k+d_hat+1}`` of the estimated model with ``u_k = 0``, from ``x_k`` and
#: its own past inputs (``predict``), obeys ``z_{k+1} = phi z_k + (phi gamma1 + gamma2) u_k``, a delay-free
#: loop; the law puts its pole at ``pole``: ``u_k = (pole - phi_hat) z_k / max(phi_hat gamma1_hat +
#: gamma2_hat, min(phi_min, 1) gamma_min)``, so that (for the estimated model) ``z_{k+1} = pole z_k`` and
#: ``x_{k+d_hat+1}`` decays like ``pole^k`` after the delay.
#:
#: Start: the theta0 entries ``[phi, psi_{d_hat}, psi_{d_hat+1}]`` (phi guarded unless ``project_theta0 =
#: False``), or ``[phi, S/2, S/2]`` with ``initial_gain = "total"`` (``fixed_delay_rls``'s), covariance
#: ``P0 I_3``; the (18) is the covariance form. ``project_theta0`` and ``initial_gain`` are the ``[regulator]``
#: keys it reads.
#:
#: Options (``[controller]`` table), with their defaults:
#:
#: * ``pole`` in ``[0, 1)``, default 0.5: the designed closed-loop pole of the predicted state. ``pole = 0``
#:   is deadbeat, and with ``forgetting = 1`` it is ``fixed_delay_rls`` exactly. 0.5 is this package's choice:
#:   half the deadbeat gain's distance per step, an input ``(phi - pole) / phi`` times the deadbeat one, so a
#:   wrong delay or a poor early estimate is amplified less (less aggressive than deadbeat, still settling in
#:   a few steps after the delay).
#: * ``forgetting`` lambda in ``(0, 1]``, default 1 (plain (17)-(18)): below 1 it tracks drift and a delay's
#:   change, at the price of covariance wind-up (``P`` grows like ``lambda^-k``) once the state has settled
#:   and nothing excites the estimator.
ADAPTIVE_PREDICTOR = _builtin(
    "adaptive_predictor",
    _predictor_init,
    _predictor_step,
    told=("d_hat",),
    options=PREDICTOR_OPTIONS,
    check=_predictor_check,
)
#: Multiple-model switching with normalised prediction errors, a dwell time and a chosen initial model.
#:
#: Law, at step k: ``multi_model``'s bank (``p + 1`` 3-parameter RLS estimators, ``d_hat = j = 0 .. p``, all fed
#: the applied input, each from the theta0 entries ``[phi, psi_j, psi_{j+1}]``, covariance ``P0 I_3``,
#: adapting for ``k > k0``), each with the index ``J_j = lambda J_j + e_j^2 / (1 + |r_j|^2)``: the a priori
#: prediction error ``e_j = x_k - theta_j' r_j`` normalised by its regressor ``r_j = [x_{k-1}, u_{k-1-j},
#: u_{k-2-j}]`` (the Euclidean norm, so a large state or input does not by itself decide the choice). With the
#: active model i applied for ``n_i`` steps so far, it switches to ``j = argmin J`` only when ``n_i >= dwell``
#: and ``(1 + h) J_j < J_i``; then the certainty-equivalent deadbeat law of the active model (the oracle's
#: law with its estimates and delay, ``fixed_delay_rls``'s guards).
#:
#: Options (``[controller]`` table), with their defaults; ``project_theta0`` and ``initial_gain`` (how each
#: model reads theta0, as ``fixed_delay_rls``) are the ``[regulator]`` keys it reads:
#:
#: * ``forgetting`` lambda in ``(0, 1]``, default 0.9 (``multi_model``'s).
#: * ``hysteresis`` h, finite ``>= 0``, default 0.1 (``multi_model``'s).
#: * ``dwell``, a whole number ``>= 1``, default 5: the fewest steps a model is applied before another may
#:   replace it (1: no dwell time; with ``dwell = 1`` and unnormalised errors it would be ``multi_model``).
#: * ``initial``: the model applied first, ``"zero"`` (``d_hat = 0``, the default), ``"p"`` (the bound, as
#:   ``multi_model`` starts) or a whole number j (``d_hat = min(j, p)``). No fixed start is neutral: until
#:   its first switch the controller is the known-delay one in the cells whose delay is the initial model's.
#:   ``"zero"`` assumes nothing beyond a delay-free plant, and it does not coincide with ``fixed_delay_rls``'s
#:   default guess (``d_hat = p``), nor with ``multi_model``, in the ``d = p`` cells the paper's study
#:   reports; ``multi_model`` with its ``d_hat = p`` start is the known-delay controller in every one of
#:   them.
SWITCHING = _builtin("switching", _switching_init, _switching_step, options=SWITCHING_OPTIONS, check=_switching_check)
