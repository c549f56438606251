"""The paper's invariants as hypothesis properties, on the JAX kernel and on the numpy loop reference.

Each property draws a batch of cases (``jaxdelay.testing.batches``) per example, runs it through the kernel in
one call (``testing.kernel_trace``: the kernel's own ``step``, with the regulator's whole state per step,
padded to one length so that a single compiled kernel serves every example) and runs the loop reference on
the first ``N_REFERENCE`` draws; the same check function is applied to both.

The identities are checked step by step on one run's own values, so rounding is local, and each tolerance
is relative to the magnitudes of the terms of that identity at that step. Steps from the first one where
``|x|`` or ``|u|`` passes ``CUTOFF * max(1, |x0|)`` (or anything is not finite) on are not checked: past a
large transient the computed values are dominated by rounding (tests/test_kernel.py); nor are steps after
the loop has decayed below ``DECAYED`` (1e-200), where products underflow toward the subnormals and
rounding stops being relative.

Theorem 1 does not hold on the whole of Assumptions 1-3: hypothesis and the falsifier find diverging plants
there, and the ones found are pinned below as explicit cases that assert the failure as observed. The
property itself is checked on the documented region around the paper's own example (``THEOREM_1_REGION``).
The mutation tests at the end flip one sign in (13) or (18) and assert that the checks catch it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import jaxdelay as jd
from jaxdelay import falsify, paper, reference, testing
from jaxdelay.loop import kernel
from jaxdelay.loop.inputs import build_draws
from jaxdelay.model import regulator as reg
from jaxdelay.study.spec import SweepSpec

MAX_P = 10
MAX_EXCESS = 3
N_PAD = MAX_P + 3  # every batch is padded to this length ...
HISTORY = MAX_P + MAX_EXCESS + 2  # ... and keeps this many past inputs: one compiled kernel for all
BATCH = 8
STEPS = 80
N_REFERENCE = 2
CUTOFF = 1e6
DECAYED = 1e-200
EPS = np.finfo(np.float64).eps

#: Any draw: d > p, outside Assumptions 2-3, tiny phi_min, phi next to phi_min, large P0, k0 > 0, both forms.
ANY_DRAW = dict(delay="any", assumptions=None, k0=None, max_p=MAX_P, max_excess=MAX_EXCESS)
#: Draws inside Assumptions 1-3 (d <= p, phi >= phi_min, gamma1 + gamma2 >= gamma_min, gammas >= 0).
IN_ASSUMPTIONS = dict(delay="within", assumptions=True, k0=None, max_p=MAX_P)


# ------------------------------------------------------------------------------------------------------
# One run of one draw, from the kernel or the reference, in one layout.
# ------------------------------------------------------------------------------------------------------


class Run:
    """One draw's run, unpadded (``n = p + 3``), indexed by step; every array holds the value after step k.

    ``theta_hat``, ``beta``, ``P``, ``P_inv``, ``zeta`` are theta_hat_k, beta_hat_k, P_k, P_k^-1 and zeta_k;
    ``P0`` is the covariance before step 0, ``truth`` the true theta of (6)-(7) or None where ``d > p``;
    ``project`` is that implementation's L; ``horizon`` the number of steps checked (see the module doc).
    """

    def __init__(self, source, draw, *, x, u, eta, theta_hat, beta, P, P_inv, zeta, V, projected, P0, project):
        self.source, self.draw = source, draw
        self.x, self.u, self.eta, self.theta_hat, self.beta = x, u, eta, theta_hat, beta
        self.P, self.P_inv, self.zeta, self.V, self.projected, self.P0, self.project = (
            P,
            P_inv,
            zeta,
            V,
            projected,
            P0,
            project,
        )
        plant, config = draw.plant, draw.config
        self.p, self.k0 = int(config.p), int(config.k0)
        self.phi_min, self.gamma_min = float(config.phi_min), float(config.gamma_min)
        n = self.p + 3
        representable = bool(reg.representable(plant.gamma2, plant.d, self.p))
        truth = reg.true_theta(plant.phi, plant.gamma1, plant.gamma2, plant.d, n)
        self.truth = np.asarray(truth) if representable else None
        self.inside = testing.in_assumptions(plant, config) and plant.gamma1 >= 0 and plant.gamma2 >= 0
        scale = CUTOFF * max(1.0, abs(float(draw.x0)))
        with np.errstate(invalid="ignore"):
            ok = (np.abs(x) < scale) & (np.abs(u) < scale) & np.all(np.isfinite(theta_hat), axis=1)
            ok &= np.all(np.isfinite(P.reshape(len(x), -1)), axis=1) & np.isfinite(eta)
            size = np.maximum(np.abs(x), np.abs(u))
            ok &= ~((size > 0) & (size < DECAYED))  # decayed toward the subnormals: rounding is no longer relative
        self.horizon = x.size if ok.all() else int(np.argmin(ok))

    def __repr__(self):
        return f"{self.source} run of {self.draw}"


def unstack(batch: testing.Draw, i: int) -> testing.Draw:
    plant = jd.DiscretePlant(*(np.asarray(f)[i].item() for f in batch.plant))
    c = batch.config
    config = jd.RegulatorConfig(
        p=int(c.p[i]), phi_min=float(c.phi_min[i]), gamma_min=float(c.gamma_min[i]), P0=float(c.P0[i]), k0=int(c.k0[i])
    )
    return testing.Draw(plant, config, float(batch.x0[i]))


_kernel_project = jax.jit(jax.vmap(reg.project, in_axes=(0, None, None, None)))


def kernel_runs(batch: testing.Draw, n_steps: int = STEPS) -> list[Run]:
    trace = testing.kernel_trace(batch.plant, batch.config, batch.x0, n_steps, n=N_PAD, history_length=HISTORY)
    runs = []
    for i in range(len(batch.x0)):
        draw = unstack(batch, i)
        n = draw.config.p + 3
        mask = jnp.asarray(trace.mask[i])

        def project(thetas, draw=draw, mask=mask, n=n):
            padded = np.zeros((len(thetas), N_PAD))
            padded[:, :n] = thetas
            out, _ = _kernel_project(jnp.asarray(padded), draw.config.phi_min, draw.config.gamma_min, mask)
            return np.asarray(out)[:, :n]

        runs.append(
            Run(
                "kernel",
                draw,
                x=trace.x[i],
                u=trace.u[i],
                eta=trace.eta[i],
                theta_hat=trace.theta_hat[i, :, :n],
                beta=trace.beta[i, :, : n - 1],
                P=trace.P[i, :, :n, :n],
                P_inv=trace.P_inv[i, :, :n, :n],
                zeta=trace.zeta[i, :, :n],
                V=trace.V[i],
                projected=trace.projected[i],
                P0=trace.P0[i, :n, :n],
                project=project,
            )
        )
    return runs


def reference_run(draw: testing.Draw, n_steps: int = STEPS) -> Run:
    plant, config = draw.plant, draw.config
    with np.errstate(all="ignore"):
        r = reference.simulate(
            plant.phi,
            plant.gamma1,
            plant.gamma2,
            plant.d,
            config.p,
            draw.x0,
            n_steps,
            phi_min=config.phi_min,
            gamma_min=config.gamma_min,
            P0=config.P0,
            k0=config.k0,
        )
        n = config.p + 3
        P0 = config.P0 * np.eye(n)
        # P_k^-1 accumulated as (18) inverted, for V (24); the kernel does the same.
        P_inv, current = np.empty((n_steps, n, n)), np.linalg.inv(P0)
        for k in range(n_steps):
            if k > config.k0:
                current = current + np.outer(r["zeta"][k - 1], r["zeta"][k - 1])
            P_inv[k] = current
        beta = np.array([reference.betas(t) for t in r["theta_hat"]])
        V = np.full(n_steps, np.nan)
        if reg.representable(plant.gamma2, plant.d, config.p):
            error = np.asarray(reg.true_theta(plant.phi, plant.gamma1, plant.gamma2, plant.d, n)) - r["theta_hat"]
            V = np.einsum("si,sij,sj->s", error, P_inv, error)

    def project(thetas, config=config):
        return np.array([reference.project(t, config.phi_min, config.gamma_min) for t in thetas])

    return Run(
        "reference",
        draw,
        x=r["x"],
        u=r["u"],
        eta=r["eta"],
        theta_hat=r["theta_hat"],
        beta=beta,
        P=r["P"],
        P_inv=P_inv,
        zeta=r["zeta"],
        V=V,
        projected=r["projected"],
        P0=P0,
        project=project,
    )


def all_runs(batch: testing.Draw, n_steps: int = STEPS) -> list[Run]:
    runs = kernel_runs(batch, n_steps)
    return runs + [reference_run(run.draw, n_steps) for run in runs[:N_REFERENCE]]


def previous(a, first):
    """``a`` shifted one step later along axis 0, with ``first`` in front: the value after step k-1."""
    return np.concatenate([np.asarray(first)[None], a[:-1]])


def close(name, run, value, expected, scale, rtol):
    """Assert |value - expected| <= rtol * scale element-wise, naming the first failing step."""
    value, expected, scale = np.broadcast_arrays(value, expected, rtol * np.asarray(scale))
    with np.errstate(invalid="ignore"):
        bad = ~(np.abs(value - expected) <= scale + 1e-300)
    if np.any(bad):
        k = tuple(np.argwhere(bad)[0])
        raise AssertionError(
            f"{name} fails at index {k} of {run!r}: {value[k]!r} vs {expected[k]!r} "
            f"(|difference| = {abs(value[k] - expected[k]):.3g} = "
            f"{abs(value[k] - expected[k]) / scale[k]:.3g} of the tolerance {scale[k]:.3g})"
        )


# ------------------------------------------------------------------------------------------------------
# The checks: each raises AssertionError naming the step; used by the properties and the mutation tests.
# ------------------------------------------------------------------------------------------------------


def check_covariance_18(run: Run):
    """P_k stays exactly symmetric and positive definite, held for k <= k0, and P_k^-1 = P_{k-1}^-1 + zeta zeta'.

    The inverse form is checked without inverting anything: multiplied by P_k on the left and P_{k-1} on the
    right it reads ``P_{k-1} = P_k + (P_k zeta)(P_{k-1} zeta)'`` (zeta = zeta_{k-1}). Positive definiteness is
    checked (Cholesky) where P_k is well conditioned (cond < 1e10, from P_k and P_k^-1): beyond, rounding
    alone decides the sign of its smallest eigenvalue.
    """
    h = run.horizon
    P, P_inv = run.P[:h], run.P_inv[:h]
    P_prev, z = previous(P, run.P0), previous(run.zeta[:h], np.zeros(run.p + 3))
    assert np.array_equal(P, np.swapaxes(P, 1, 2)), f"P_k not symmetric in {run!r}"
    adapt = np.arange(h) > run.k0
    assert np.array_equal(P[~adapt], P_prev[~adapt]), f"P_k changed while adaptation is held (k <= k0) in {run!r}"
    a, b = np.einsum("sij,sj->si", P, z), np.einsum("sij,sj->si", P_prev, z)
    residual = P_prev - P - a[:, :, None] * b[:, None, :]
    # Rounding: each entry of P_k is off by ~eps |P_{k-1}|, and P_k zeta multiplies that by |zeta|.
    size = np.abs(P_prev).max(axis=(1, 2))
    scale = size + (np.abs(P).max(axis=(1, 2)) + size) * np.abs(z).sum(1) * np.abs(b).max(1)
    close(
        "P_{k-1} = P_k + P_k zeta zeta' P_{k-1} (18)",
        run,
        residual[adapt],
        0.0,
        scale[adapt, None, None],
        64 * EPS * (run.p + 3),
    )
    condition = np.linalg.norm(P, np.inf, axis=(1, 2)) * np.linalg.norm(P_inv, np.inf, axis=(1, 2))
    well = condition < 1e10
    try:
        np.linalg.cholesky(P[well])
    except np.linalg.LinAlgError:
        raise AssertionError(f"a well-conditioned P_k is not positive definite in {run!r}") from None


def check_projection(run: Run):
    """L's output is feasible and a fixed point of L, it is what (17) produces, and it satisfies (26).

    Feasible: ``phi_hat >= phi_min``, every ``psi_hat >= 0`` and not all zero, so beta_hat_0 (20) > 0.
    (17): ``theta_hat_k = L[theta_hat_{k-1} + P_k zeta_{k-1} eta_k]`` on adapting steps. (26): where the
    true theta meets Assumptions 1-3 with ``gamma1, gamma2 >= 0``, L moves the RLS estimate no further from it.
    """
    h = run.horizon
    theta = run.theta_hat[:h]
    assert np.all(theta[:, 0] >= run.phi_min), f"phi_hat < phi_min in {run!r}"
    assert np.all(theta[:, 1:] >= 0.0) and np.all(theta[:, 1:].max(axis=1) > 0.0), f"psi_hat infeasible in {run!r}"
    assert np.array_equal(run.project(theta), theta), f"L[theta_hat_k] != theta_hat_k in {run!r}"
    adapt = np.flatnonzero(np.arange(h) > run.k0)
    if adapt.size == 0:
        return
    z, eta = run.zeta[adapt - 1], run.eta[adapt, None]
    step = np.einsum("sij,sj->si", run.P[adapt], z) * eta
    rls = theta[adapt - 1] + step
    out = run.project(rls)
    # P_k zeta recomputed here from P_k carries ~eps |P_{k-1}| |zeta| of rounding (the kernel divides P_{k-1} zeta).
    P_prev = run.P[adapt - 1]
    rounding = 64 * EPS * (run.p + 3) * np.abs(P_prev).max(axis=(1, 2))[:, None] * np.abs(z).sum(1, keepdims=True)
    scale = np.abs(theta[adapt - 1]).max(1, keepdims=True) + np.abs(step).max(1, keepdims=True)
    close(
        "theta_hat_k = L[theta_hat_{k-1} + P_k zeta_{k-1} eta_k] (17)",
        run,
        out,
        theta[adapt],
        scale + 1e9 * rounding * np.abs(eta),
        1e-9,
    )
    if run.truth is not None and run.inside:
        before = np.sum((run.truth - rls) ** 2, axis=1)
        after = np.sum((run.truth - out) ** 2, axis=1)
        close("(26)", run, np.maximum(after - before, 0.0), 0.0, before + after, 1e-13)


def check_beta_12(run: Run):
    """beta_hat_k from (13) inverts (12): psi_hat_k = (12)(phi_hat_k, beta_hat_k), at every step."""
    h = run.horizon
    theta, beta = run.theta_hat[:h], run.beta[:h]
    psi = np.array([reference.psis(t[0], b) for t, b in zip(theta, beta, strict=True)]).reshape(h, -1)
    scale = np.abs(beta).max(1, keepdims=True) * np.maximum(1.0, theta[:, :1])
    close("(12) of beta_hat (13) = psi_hat", run, psi, theta[:, 1:], scale, 64 * EPS * (run.p + 3))


def check_eta(run: Run):
    """Under (15), eta_k of (8) is x_k - theta_hat_{k-1} . zeta_{k-1} (any plant), and (16) where d <= p.

    (16): ``eta_k = (theta - theta_hat_{k-1}) . zeta_{k-1}`` for k >= 1; ``eta_0 = x_0`` (no input before
    step 0). The scale of each step is the sum of the magnitudes of every term of (8) and of the dot products.
    """
    h = run.horizon
    assert run.eta[0] == run.x[0], f"eta_0 != x_0 in {run!r}"
    if h < 2:
        return
    x, eta = run.x[1:h], run.eta[1:h]
    theta_prev, z, beta_prev = run.theta_hat[: h - 1], run.zeta[: h - 1], run.beta[: h - 1]
    terms_8 = np.abs(x) + np.sum(np.abs(beta_prev[:, 1:] * z[:, 1:-1]), axis=1)
    dot = np.sum(theta_prev * z, axis=1)
    scale = terms_8 + np.sum(np.abs(theta_prev * z), axis=1)
    close("eta_k = x_k - theta_hat_{k-1} . zeta_{k-1}", run, eta, x - dot, scale, 64 * EPS * (run.p + 3))
    if run.truth is not None:
        scale16 = scale + np.sum(np.abs(run.truth * z), axis=1)
        close(
            "(16) eta_k = (theta - theta_hat_{k-1}) . zeta_{k-1}",
            run,
            eta,
            np.sum((run.truth - theta_prev) * z, axis=1),
            scale16,
            64 * EPS * (run.p + 3),
        )


def check_lyapunov_32(run: Run, record: list | None = None):
    """Where L is inactive, V_k - V_{k-1} = -eta_k^2 / (1 + zeta' P_{k-1} zeta) (32), to rounding.

    V (24) is held while adaptation is (k <= k0). Where L is active (32) is not claimed by this test: the
    paper gets there through (27), which does not follow from (26) in the P_k^-1 metric; those steps are
    counted into ``record`` (does V rise? does (27) fail?), not asserted.
    """
    if run.truth is None:
        return
    h = run.horizon
    k = np.arange(1, h)
    V, V_prev = run.V[1:h], run.V[: h - 1]
    error = run.truth - run.theta_hat[:h]
    V_abs = np.einsum("si,sij,sj->s", np.abs(error), np.abs(run.P_inv[:h]), np.abs(error))
    scale = V_abs[1:] + V_abs[:-1]
    held = k <= run.k0
    assert np.array_equal(V[held], V_prev[held]), f"V changed while adaptation is held in {run!r}"
    z, P_prev = run.zeta[: h - 1], run.P[: h - 1]
    predicted = -(run.eta[1:h] ** 2) / (1.0 + np.einsum("si,sij,sj->s", z, P_prev, z))
    # With delta = eta_k - (theta - theta_hat_{k-1}) . zeta_{k-1}, the rounding residual of (16) (see
    # check_eta), the algebra of (28)-(32) gives V_k - V_{k-1} = -eta_k^2 / (1 + zeta' P_{k-1} zeta) + delta^2.
    terms = (
        np.abs(run.x[1:h])
        + np.sum(np.abs(run.beta[: h - 1, 1:] * z[:, 1:-1]), axis=1)
        + np.sum(np.abs((run.theta_hat[: h - 1]) * z) + np.abs(run.truth * z), axis=1)
    )
    delta = 64 * EPS * (run.p + 3) * terms
    # Each P_j is P_{j-1} minus a correction: its entries carry ~eps |P_{j-1}| of rounding, which stays in
    # every later P_k. Relative to P_k (the inverse of P_k^-1) that is eps max_j |P_j| |P_k^-1|: large after a
    # large P0, once P_k has shrunk.
    largest = np.maximum.accumulate(np.linalg.norm(previous(run.P[:h], run.P0), np.inf, axis=(1, 2)))
    rho = 64 * EPS * (run.p + 3) * largest[1:] * np.linalg.norm(run.P_inv[1:h], np.inf, axis=(1, 2))
    free = ~held & ~run.projected[1:h]
    close(
        "(32) V_k - V_{k-1} = -eta_k^2 / (1 + zeta' P_{k-1} zeta)",
        run,
        (V - V_prev)[free],
        predicted[free],
        ((scale + np.abs(predicted)) * (1.0 + 1e9 * rho) + 1e9 * delta**2)[free],
        1e-9,
    )
    if record is not None:
        active = np.flatnonzero(~held & run.projected[1:h])
        rls = run.theta_hat[active] + np.einsum("sij,sj->si", run.P[active + 1], z[active]) * run.eta[active + 1, None]
        rls_error = run.truth - rls
        V_rls = np.einsum("si,sij,sj->s", rls_error, run.P_inv[active + 1], rls_error)
        rise = (V - V_prev)[active]
        with np.errstate(divide="ignore", invalid="ignore"):
            relative_rise = np.where(V_prev[active] > 0, rise / V_prev[active], 0.0)
        record.append(
            {
                "source": run.source,
                "steps": int(h - 1),
                "projected": int(active.size),
                "V_rose": int(np.sum(rise > 1e-9 * V_prev[active])),
                "27_failed": int(np.sum(V[active] > V_rls * (1 + 1e-9) + 1e-300)),
                "largest_relative_rise": float(np.max(relative_rise, initial=0.0)),
            }
        )


# ------------------------------------------------------------------------------------------------------
# The strategies deliver what they promise, and reach the corners the invariants are delicate in.
# ------------------------------------------------------------------------------------------------------


@given(st.data())
def test_strategies_keep_their_promises(data):
    delay = data.draw(st.sampled_from(["within", "beyond"]))
    assumptions = data.draw(st.booleans())
    form = data.draw(st.sampled_from(["discrete", "continuous"]))
    zero = data.draw(st.sampled_from([None, True, False]))
    plant, config, x0 = data.draw(testing.draws(delay=delay, assumptions=assumptions, form=form, unstable_zero=zero))
    assert (plant.d <= config.p) == (delay == "within")
    inside_2_3 = plant.phi >= config.phi_min and plant.gamma1 + plant.gamma2 >= config.gamma_min
    assert inside_2_3 == assumptions
    if zero is not None:
        assert (abs(plant.gamma2) > abs(plant.gamma1)) == zero
    if form == "continuous" or assumptions:
        assert plant.gamma1 * plant.gamma2 >= 0 and plant.phi > 0
    assert config.theta0 is None and abs(x0) <= 5.0


CORNERS = {
    "d > p": lambda c: c.plant.d > c.config.p,
    "tiny phi_min": lambda c: c.config.phi_min < 1e-4,
    "phi next to phi_min": lambda c: 0.0 <= c.plant.phi / c.config.phi_min - 1.0 < 1e-9,
    "large P0": lambda c: c.config.P0 > 1e6,
    "unstable zero": lambda c: c.plant.gamma2 > c.plant.gamma1 > 0,
    "outside Assumption 2": lambda c: c.plant.phi < c.config.phi_min,
    "outside Assumption 3": lambda c: c.plant.gamma1 + c.plant.gamma2 < c.config.gamma_min,
    "k0 > 0": lambda c: c.config.k0 > 0,
}


@pytest.mark.parametrize("corner", CORNERS)
def test_the_wide_strategy_reaches_every_corner(corner):
    from hypothesis import Phase, find, settings

    once = settings(derandomize=True, max_examples=1000, database=None, phases=[Phase.generate])  # no shrinking
    assert CORNERS[corner](find(testing.draws(**ANY_DRAW), CORNERS[corner], settings=once))


# ------------------------------------------------------------------------------------------------------
# The invariants as properties.
# ------------------------------------------------------------------------------------------------------


@given(testing.batches(BATCH, **ANY_DRAW))
def test_covariance_stays_spd_and_its_inverse_gains_zeta_zeta_18(batch):
    for run in all_runs(batch):
        check_covariance_18(run)


@given(testing.batches(BATCH, **ANY_DRAW))
def test_projection_output_is_feasible_idempotent_and_satisfies_26(batch):
    for run in all_runs(batch):
        check_projection(run)


@given(testing.batches(BATCH, **ANY_DRAW))
def test_beta_13_inverts_12_along_the_trajectory(batch):
    for run in all_runs(batch):
        check_beta_12(run)


@given(testing.batches(BATCH, **ANY_DRAW))
def test_eta_8_is_the_prediction_error_and_16_holds_when_d_le_p(batch):
    for run in all_runs(batch):
        check_eta(run)


@given(testing.batches(BATCH, **IN_ASSUMPTIONS))
def test_lyapunov_difference_32_where_projection_is_inactive(batch):
    for run in all_runs(batch):
        check_lyapunov_32(run)


# ------------------------------------------------------------------------------------------------------
# (26) and (27): where the paper's argument for (32) on projected steps breaks.
# ------------------------------------------------------------------------------------------------------


def test_26_fails_for_a_negative_gamma2_that_assumption_3_admits():
    """(26) needs every true psi >= 0. Assumption 3 only bounds gamma1 + gamma2, so it admits gamma2 < 0,
    and then L moves the true theta itself: x[k+1] = x[k] + 1.5 u[k] - 0.5 u[k-1], p = 0."""
    plant, config = jd.DiscretePlant(1.0, 1.5, -0.5, 0), jd.RegulatorConfig(0, paper.PHI_MIN, paper.GAMMA_MIN)
    assert testing.in_assumptions(plant, config)
    truth = np.asarray(reg.true_theta(plant.phi, plant.gamma1, plant.gamma2, plant.d, 3))
    projected = reference.project(truth, config.phi_min, config.gamma_min)
    assert np.sum((truth - projected) ** 2) == pytest.approx(0.25)  # > 0 = |theta - theta|^2: (26) fails


def test_27_does_not_follow_from_26_so_V_rises_where_L_acts():
    """(27) applies (26) in the P_k^-1 metric, where L is no projection. On the delay-free integrator below
    (a Theorem 1 counterexample) V rises on steps where L acts, above the value (27) bounds it by, while on
    every step where L is inactive (32) holds."""
    batch = testing.stack([testing.Draw(jd.DiscretePlant(1.0, 5.0, 0.0, 0), paper.config(0), 5.0)] * BATCH)
    run = kernel_runs(batch, STEPS)[0]
    record = []
    check_lyapunov_32(run, record)
    (seen,) = record
    assert seen["projected"] > 10 and seen["V_rose"] > 5 and seen["27_failed"] > 5, seen


# ------------------------------------------------------------------------------------------------------
# Theorem 1.
# ------------------------------------------------------------------------------------------------------

T1_STEPS = 1500
T1_SETTLED_FROM = 1000  # |x_k|, |u_k| <= T1_TOL |x0| for every k in [T1_SETTLED_FROM, T1_STEPS)
T1_TOL = 1e-6
T1_BATCH = 16

#: The region the Theorem 1 property is checked on: the neighbourhood of the paper's Section 4 example,
#: where the paper's own simulations live. phi in [0.95, 1.1] (the paper's 1.05), gamma1 + gamma2 in [1, 3]
#: (its 2.1) split either way (so sampled zeros outside the unit circle, as its -1.1), discrete or sampled
#: from continuous time, every 0 <= d <= p <= 10 (it has p = 5 and 10), P0 in [5, 20] (its 5), |x0| in
#: [1, 5] (its 2), its phi_min, gamma_min and theta0, k0 = 0.
#: Why not all of Assumptions 1-3: the theorem fails there (the pinned counterexamples below, found by
#: hypothesis and by the falsifier, and test_theorem_1_fails_somewhere_inside_the_assumptions).
#: Why P0 >= 5: the theorem gives no rate, and adaptation slows with P0 x0^2; below the paper's P0 the
#: corners settle after the horizon (the pinned slow case: hypothesis's thorough profile found it at P0 = 1).
#: On a grid of the corners (phi, gain, split, |x0| at their bounds, every d <= p <= 10) the slowest settles
#: at step 389 for P0 = 5, 322 for P0 = 20; the horizon is not tuned to pass.
THEOREM_1_REGION = dict(
    delay="within",
    assumptions=True,
    form="either",
    max_p=MAX_P,
    phi=st.floats(0.95, 1.1),
    gain=st.floats(1.0, 3.0),
    P0=st.floats(np.log10(5.0), np.log10(20.0)).map(lambda e: float(min(max(10.0**e, 5.0), 20.0))),
    phi_min=paper.PHI_MIN,
    gamma_min=paper.GAMMA_MIN,
    k0=0,
    x0=st.floats(1.0, 5.0).flatmap(lambda m: st.sampled_from([m, -m])),
)


def settled(x, u, x0):
    """Per draw: |x_k| and |u_k| <= T1_TOL |x0| from step T1_SETTLED_FROM to the horizon (NaN is not)."""
    tail = np.maximum(np.abs(x[..., T1_SETTLED_FROM:]), np.abs(u[..., T1_SETTLED_FROM:]))
    with np.errstate(invalid="ignore"):
        return np.all(tail <= T1_TOL * np.abs(np.asarray(x0))[..., None], axis=-1)


def kernel_xu(batch: testing.Draw, n_steps: int):
    params, start, _, _ = build_draws(batch.plant, batch.config, batch.x0, n=N_PAD, history_length=HISTORY)
    with np.errstate(all="ignore"):
        info = jax.device_get(
            kernel.rollout_batch(params, start, None, n_steps=n_steps, history_length=HISTORY, scenario=jd.Scenario())
        )
    return info.x, info.u


@given(testing.batches(T1_BATCH, **THEOREM_1_REGION))
def test_theorem_1_x_and_u_vanish_around_the_paper_example(batch):
    assert np.all(testing.in_assumptions(batch.plant, batch.config))
    x, u = kernel_xu(batch, T1_STEPS)
    ok = settled(x, u, batch.x0)
    assert ok.all(), f"not settled: {[unstack(batch, i) for i in np.flatnonzero(~ok)]}"
    plant, config, x0 = unstack(batch, 0)
    ref = reference.simulate(
        *plant, config.p, x0, T1_STEPS, phi_min=config.phi_min, gamma_min=config.gamma_min, P0=config.P0
    )
    assert settled(ref["x"], ref["u"], x0), f"reference did not settle: {unstack(batch, 0)}"


def test_theorem_1_gives_no_rate_a_small_P0_x0_corner_settles_late():
    """Inside the paper's neighbourhood but with P0 = 1 and |x0| = 1 (the adaptation gain scales with
    P0 x0^2), hypothesis's thorough profile found a draw that has not settled by the property's horizon. It
    is slow, not a counterexample: it settles at step 2465 (kernel and reference agree)."""
    plant, config = jd.DiscretePlant(1.0625, 0.0, 2.0, 5), jd.RegulatorConfig(8, paper.PHI_MIN, paper.GAMMA_MIN, P0=1.0)
    x, u = kernel_xu(testing.stack([testing.Draw(plant, config, 1.0)]), 3000)
    size = np.maximum(np.abs(x[0]), np.abs(u[0]))
    assert not settled(x[:, :T1_STEPS], u[:, :T1_STEPS], [1.0])[0]
    assert np.flatnonzero(size > T1_TOL).max() + 1 == 2466 and np.all(np.isfinite(size)) and size.max() < 2
    ref = reference.simulate(*plant, 8, 1.0, 2500, phi_min=paper.PHI_MIN, gamma_min=paper.GAMMA_MIN, P0=1.0)
    assert np.flatnonzero(np.maximum(np.abs(ref["x"]), np.abs(ref["u"])) > T1_TOL).max() == 2465


#: Theorem 1 counterexamples inside Assumptions 1-3 (d <= p, phi >= phi_min, gamma1 + gamma2 >= gamma_min,
#: gamma1, gamma2 >= 0), the paper's phi_min = 0.5, gamma_min = 0.01 and theta0: (plant (phi, gamma1, gamma2,
#: d), p, x0, P0, the step at which |x| first exceeds 1e12 max(1, |x0|), how they were found).
#: The settings they need (analyses/defaults.py, README "Defaults as a sensitivity"): phi_min = 0.5 (the
#: package's default, not the paper's) with the paper's theta0 lifted by L at k = 0 (project_theta0, the
#: default). At phi_min = 0.05, where the paper's theta0 is inside L's set, all five converge
#: (test_pinned_counterexamples_converge_at_a_paper_consistent_phi_min); at phi_min = 0.5 without L at k = 0
#: only d1-p3-unstable-zero still diverges (test_pinned_counterexamples_without_L_at_k0).
COUNTEREXAMPLES = {
    "integrator-gain-5": ((1.0, 5.0, 0.0, 0), 0, 5.0, 5.0, 66, "grid scan: delay-free integrator, paper settings"),
    "stable-phi-at-phi_min": ((0.5, 10.0, 0.0, 0), 0, 0.5, 5.0, 140, "hypothesis, shrunk, over all of 1-3"),
    "stable-gain-12": ((0.6, 12.0, 0.0, 0), 0, 0.01, 30.0, 21, "jaxdelay.falsify, shrunk"),
    "d1-p4-unstable-plant": ((1.45, 0.3, 0.0, 1), 4, -1.0, 5.0, 579, "falsify, shrunk, with d > p excluded"),
    "d1-p3-unstable-zero": ((0.58, 19.0, 50.0, 1), 3, 0.001, 5.0, 78, "falsify, shrunk, with d > p excluded"),
}


def diverge_step(x, x0):
    bad = ~(np.abs(x) <= 1e12 * max(1.0, abs(x0)))
    return int(np.argmax(bad)) if bad.any() else -1


@pytest.mark.parametrize("name", COUNTEREXAMPLES)
def test_theorem_1_counterexample_inside_the_assumptions_diverges(name):
    """Each pinned case diverges (|x| > 1e12) at the same step in the kernel, in the reference, and in the
    reference with x0 or P0 one ulp off: a property of the regulator, not of rounding. In every one L is
    active on most steps before the divergence (n_projection in the falsifier's report)."""
    (phi, gamma1, gamma2, d), p, x0, P0, step, _how = COUNTEREXAMPLES[name]
    plant = jd.DiscretePlant(phi, gamma1, gamma2, d)
    config = jd.RegulatorConfig(p, paper.PHI_MIN, paper.GAMMA_MIN, P0=P0)
    assert testing.in_assumptions(plant, config) and gamma1 >= 0 and gamma2 >= 0
    n_steps = step + 20
    x, _ = kernel_xu(testing.stack([testing.Draw(plant, config, x0)]), 600)  # one compiled kernel for all cases
    assert diverge_step(x[0], x0) == step
    with np.errstate(all="ignore"):
        for x0_, P0_ in (
            (x0, P0),
            (np.nextafter(x0, np.inf), P0),
            (np.nextafter(x0, -np.inf), P0),
            (x0, np.nextafter(P0, np.inf)),
        ):
            ref = reference.simulate(
                phi, gamma1, gamma2, d, p, x0_, n_steps, phi_min=paper.PHI_MIN, gamma_min=paper.GAMMA_MIN, P0=P0_
            )
            assert diverge_step(ref["x"], x0) == step, (x0_, P0_)


def reference_outcome(name, phi_min, project_theta0, n_steps=3000):
    """A pinned case run in the reference loop with another phi_min / project_theta0: "diverged" (past
    1e12 max(1, |x0|) or non-finite), "converged" (settled to 1e-3 |x0| and u small), else "not settled"."""
    (phi, gamma1, gamma2, d), p, x0, P0, _step, _how = COUNTEREXAMPLES[name]
    with np.errstate(all="ignore"):
        ref = reference.simulate(
            phi,
            gamma1,
            gamma2,
            d,
            p,
            x0,
            n_steps,
            phi_min=phi_min,
            gamma_min=paper.GAMMA_MIN,
            P0=P0,
            project_theta0=project_theta0,
        )
    if diverge_step(ref["x"], x0) >= 0:
        return "diverged"
    return "converged" if settled(ref["x"], ref["u"], x0) else "not settled"


def test_pinned_counterexamples_converge_at_a_paper_consistent_phi_min():
    """At phi_min = 0.05 < 0.1 the paper's theta0 is feasible, L leaves it alone at k = 0, and every pinned
    case converges, in the reference and in the kernel (one batch): they need the package's phi_min = 0.5."""
    assert [reference_outcome(name, 0.05, True) for name in COUNTEREXAMPLES] == ["converged"] * 5
    draws = []
    for (phi, gamma1, gamma2, d), p, x0, P0, _step, _how in COUNTEREXAMPLES.values():
        config = jd.RegulatorConfig(p, 0.05, paper.GAMMA_MIN, P0=P0)
        draws.append(testing.Draw(jd.DiscretePlant(phi, gamma1, gamma2, d), config, x0))
    batch = testing.stack(draws)
    x, u = kernel_xu(batch, 3000)
    assert settled(x, u, batch.x0).all()


def test_pinned_counterexamples_without_L_at_k0():
    """At phi_min = 0.5 with theta0 not passed through L at k = 0 ((17) as written), four of the five converge;
    d1-p3-unstable-zero diverges under both readings."""
    outcomes = {name: reference_outcome(name, paper.PHI_MIN, False) for name in COUNTEREXAMPLES}
    assert outcomes == {**{name: "converged" for name in COUNTEREXAMPLES}, "d1-p3-unstable-zero": "diverged"}


CENSUS_SPEC = """
seed = 1
n_steps = 600
x0 = { uniform = [-5.0, 5.0] }

[plant]
phi = { uniform = [0.5, 1.3] }
gamma1 = { uniform = [0.0, 20.0] }
gamma2 = { uniform = [0.0, 20.0] }

[regulator]
phi_min = 0.5
gamma_min = 0.01
P0 = 5.0

[grid]
replicates = 40
p = [0, 1, 2]
d = [0, 1, 2]
"""


def test_theorem_1_fails_somewhere_inside_the_assumptions():
    """The restriction of the property above hides nothing: over Assumptions 1-3 with the paper's settings
    (phi in [0.5, 1.3] > phi_min, gammas in [0, 20], d <= p <= 2), the falsifier finds draws that diverge."""
    result = falsify.falsify(SweepSpec.from_toml_text(CENSUS_SPEC), "d > p or outcome == converged", shrink=False)
    assert result.found and result.reproduced
    failing = result.failures.columns
    assert np.all(failing["d"] <= failing["p"]) and np.all(failing["phi"] >= 0.5)
    assert np.all(np.isin(failing["outcome"], [jd.OUTCOMES.index("diverged"), jd.OUTCOMES.index("non_finite")]))


# ------------------------------------------------------------------------------------------------------
# The checks can fail: one sign flipped in (13) or (18), run through the kernel with jit off so that the
# monkeypatched function is the one executed.
# ------------------------------------------------------------------------------------------------------


def betas_13_with_a_sign_flipped(theta):
    """(13) by its recurrence with ``psi_i - beta_{i+1}`` for ``psi_i + beta_{i+1}``."""
    phi, psi = theta[0], theta[1:]
    top = psi.shape[0] - 1
    beta = [None] * (top + 1)
    beta[top] = psi[top] / phi
    for i in range(top - 1, 0, -1):
        beta[i] = (psi[i] - beta[i + 1]) / phi
    beta[0] = psi[0] + beta[1]
    return jnp.stack(beta)


def rls_18_with_a_sign_flipped(theta, P, zeta_prev, eta):
    """(17)-(18) with ``P_{k-1} + ...`` for ``P_{k-1} - ...``."""
    P_zeta = reg.ordered_dot(P, zeta_prev)
    denominator = 1.0 + reg.ordered_dot(zeta_prev, P_zeta)
    return theta + (P_zeta / denominator) * eta, P + reg.outer(P_zeta, P_zeta) / denominator


#: A small fixed batch: the paper's plant with d = 0..3 under p = 3, 20 steps.
MUTATION_BATCH = testing.stack([testing.Draw(paper.plant(d), paper.config(3), paper.X0) for d in range(4)])
ALL_CHECKS = {
    "18": check_covariance_18,
    "projection": check_projection,
    "12": check_beta_12,
    "eta": check_eta,
    "32": check_lyapunov_32,
}


def mutant_runs(monkeypatch, name=None, mutant=None):
    if name is not None:
        monkeypatch.setattr(reg, name, mutant)
    with jax.disable_jit():
        return kernel_runs(MUTATION_BATCH, 20)


def test_checks_pass_on_the_mutation_batch_unmutated(monkeypatch):
    for run in mutant_runs(monkeypatch):
        assert run.horizon == 20
        for check in ALL_CHECKS.values():
            check(run)


@pytest.mark.parametrize(
    "name,mutant,caught_by",
    [
        ("betas", betas_13_with_a_sign_flipped, ("12", "eta", "32")),
        ("rls_update", rls_18_with_a_sign_flipped, ("18", "32")),
    ],
)
def test_checks_catch_a_sign_flipped_in_13_or_18(monkeypatch, name, mutant, caught_by):
    runs = mutant_runs(monkeypatch, name, mutant)
    for key in caught_by:
        with pytest.raises(AssertionError):
            for run in runs:
                ALL_CHECKS[key](run)
