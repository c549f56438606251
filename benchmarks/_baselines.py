"""The draws and the baselines of the throughput benchmark: what a user could run instead of ``run_sweep``.

* ``make_spec`` / ``sample_columns``: the benchmark's study and its sampled per-draw columns (the very draws
  ``run_sweep`` runs), so every implementation sees the same plants and initial states.
* ``reference_run``: ``jaxdelay.reference.simulate``, the plain numpy loop, one draw at a time.
* ``naive_jax``: ``jax.jit(jax.vmap(lambda ...: kernel.rollout(...)))`` over every draw at once, on one
  device, returning full trajectories (what a user gets who vmaps the per-draw kernel).
* ``numba_batch`` / ``numba_trajectory`` / ``numba_trajectories``: a ``@njit(parallel=True)`` ``prange``
  loop over draws, one draw per iteration, written from the paper's equations in the step order of
  ``jaxdelay/reference.py``, computing the sweep engine's per-draw metrics (with ``full=True`` all of
  them, Lyapunov ones included; with ``full=False`` only settle_step, peak/final |x|, peak |u|,
  projections and the divergence freeze); ``numba_trajectories`` also stores every draw's x and u.

numba is imported lazily: this module imports without it.
"""

from __future__ import annotations

import functools

import numpy as np

T = 0.1
PHI_MIN = 0.5
GAMMA_MIN = 0.01
P0 = 5.0

# Outcome codes of the sweep engine (jaxdelay.OUTCOMES order).
CONVERGED, NOT_SETTLED, DIVERGED, NON_FINITE = 0, 1, 2, 3
LYAPUNOV_RISE_RTOL = 1e-9  # jaxdelay.loop.accumulate.LYAPUNOV_RISE_RTOL

#: The engine's metric columns that ``numba_batch`` returns, in order.
METRICS = (
    "settle_step",
    "peak_abs_x",
    "peak_abs_u",
    "final_abs_x",
    "peak_ratio",
    "diverge_step",
    "outcome",
    "n_projection",
    "n_lyapunov_increase",
    "max_lyapunov_increase",
    "final_theta_error",
)


def spec_dict(p: int, n_draws: int, n_steps: int, seed: int = 0) -> dict:
    """The benchmark study: continuous plants, T = 0.1, a ~ U(-1, 1), b ~ U(0.5, 20), tau ~ U(0, p T)
    (so d <= p), x0 ~ U(-5, 5), fixed bound p, phi_min 0.5, gamma_min 0.01, P0 5."""
    return {
        "seed": seed,
        "n_draws": n_draws,
        "n_steps": n_steps,
        "T": T,
        "x0": {"uniform": [-5.0, 5.0]},
        "plant": {"a": {"uniform": [-1.0, 1.0]}, "b": {"uniform": [0.5, 20.0]}, "tau": {"uniform": [0.0, p * T]}},
        "regulator": {"p": p, "phi_min": PHI_MIN, "gamma_min": GAMMA_MIN, "P0": P0},
    }


def make_spec(p: int, n_draws: int, n_steps: int, seed: int = 0):
    from jaxdelay import SweepSpec

    return SweepSpec.from_dict(spec_dict(p, n_draws, n_steps, seed))


def sample_columns(spec) -> dict[str, np.ndarray]:
    """The sampled per-draw columns of every draw of ``spec`` (``spec.sample(arange(n))``), as numpy."""
    import jax
    import jax.numpy as jnp

    return {k: np.asarray(v) for k, v in jax.device_get(spec.sample(jnp.arange(spec.n_draws))).items()}


def subset(columns: dict, index) -> dict:
    return {k: v[index] for k, v in columns.items()}


# ----------------------------------------------------------------------------------------------------
# (b) the plain numpy reference loop
# ----------------------------------------------------------------------------------------------------


def reference_run(columns: dict, i: int, n_steps: int) -> dict:
    """``jaxdelay.reference.simulate`` on draw ``i`` of ``columns``."""
    from jaxdelay import reference

    return reference.simulate(
        float(columns["phi"][i]),
        float(columns["gamma1"][i]),
        float(columns["gamma2"][i]),
        int(columns["d"][i]),
        int(columns["p"][i]),
        float(columns["x0"][i]),
        n_steps,
        phi_min=float(columns["phi_min"][i]),
        gamma_min=float(columns["gamma_min"][i]),
        P0=float(columns["P0"][i]),
        k0=int(columns["k0"][i]),
    )


# ----------------------------------------------------------------------------------------------------
# (c) the naive JAX version: jit(vmap(scan)) over the whole batch, full trajectories
# ----------------------------------------------------------------------------------------------------


def kernel_inputs(columns: dict):
    """``(DrawParams, Start, history_length)`` for the columns, as a user builds them (``build_draws``)."""
    from jaxdelay import DiscretePlant, RegulatorConfig
    from jaxdelay.loop.inputs import build_draws

    plant = DiscretePlant(columns["phi"], columns["gamma1"], columns["gamma2"], columns["d"])
    config = RegulatorConfig(
        p=columns["p"], phi_min=columns["phi_min"], gamma_min=columns["gamma_min"], P0=columns["P0"], k0=columns["k0"]
    )
    params, start, history_length, _ = build_draws(plant, config, columns["x0"])
    return params, start, history_length


def naive_jax(n_steps: int, history_length: int):
    """``jax.jit(jax.vmap(per-draw rollout))``: one compiled call over all draws, full trajectories out."""
    import jax

    from jaxdelay import Scenario
    from jaxdelay.loop import kernel

    return jax.jit(
        jax.vmap(
            lambda params, start: kernel.rollout(
                params, start, None, n_steps=n_steps, history_length=history_length, scenario=Scenario()
            )
        )
    )


def trajectory_bytes(n_draws: int, n_steps: int, p: int) -> int:
    """Bytes of the naive version's output (``StepInfo``: x, u, eta, eta_hat, V, theta_hat (p+3), projected)."""
    return n_draws * n_steps * ((5 + p + 3) * 8 + 1)


# ----------------------------------------------------------------------------------------------------
# (d) numba: prange over draws, one draw per iteration
# ----------------------------------------------------------------------------------------------------


@functools.cache
def _numba_kernels(full: bool):
    """``(run_draw, run_batch)`` compiled by numba; ``full`` (a compile-time constant) adds the Lyapunov
    metrics (P^-1 accumulation, V (24), theta error) that the sweep engine also computes."""
    import numba

    from jaxdelay.model import paper

    FULL = full
    THETA0_PHI, THETA0_PSI = float(paper.THETA0_PHI), float(paper.THETA0_PSI)
    jit = functools.partial(numba.njit, error_model="numpy", cache=False)

    @jit
    def project(src, dst, phi_min, gamma_min):
        """L of (19), (21), (22) from ``src`` into ``dst``; returns whether it changed anything."""
        n = src.shape[0]
        t0 = src[0]
        dst[0] = phi_min if t0 <= phi_min else t0  # (19); NaN passes through, as in the reference
        all_non_positive = True
        for j in range(1, n):
            if not src[j] <= 0.0:
                all_non_positive = False
        for j in range(1, n):
            if all_non_positive:
                dst[j] = gamma_min / (n - 1)  # (22), spread over the p + 2 psi's (Remark 3)
            else:
                dst[j] = 0.0 if src[j] <= 0.0 else src[j]  # (21)
        changed = False
        for j in range(n):
            if dst[j] != src[j]:
                changed = True
        return changed

    @jit
    def betas(theta, beta):
        """beta_hat of (13) by the recurrence beta_{p+1} = psi_{p+1}/phi, beta_i = (psi_i + beta_{i+1})/phi,
        beta_0 = psi_0 + beta_1 (theta = [phi, psi_0 .. psi_{p+1}], beta has p + 2 entries)."""
        phi = theta[0]
        top = beta.shape[0] - 1
        beta[top] = theta[top + 1] / phi
        for i in range(top - 1, 0, -1):
            beta[i] = (theta[i + 1] + beta[i + 1]) / phi
        beta[0] = theta[1] + beta[1]

    @jit
    def run_draw(phi, gamma1, gamma2, d, p, x0, phi_min, gamma_min, p0, k0, n_steps, settle_tol, bound, x_out, u_out):
        """One draw's closed loop and its metrics; records x_k, u_k into x_out, u_out if they are long enough."""
        n = p + 3
        record = x_out.shape[0] >= n_steps
        theta = np.empty(n)  # theta_hat_{k-1} = [phi_hat, psi_hat_0 .. psi_hat_{p+1}]
        rls = np.empty(n)
        for j in range(n):
            rls[j] = THETA0_PHI if j == 0 else THETA0_PSI
        project(rls, theta, phi_min, gamma_min)  # theta_hat_0 = L[theta0]
        beta = np.empty(n - 1)
        betas(theta, beta)
        P = np.zeros((n, n))
        for j in range(n):
            P[j, j] = p0
        zeta = np.zeros(n)  # zeta_{k-1} = [x_{k-1}, u_{k-1}, u_{k-2}, ..., u_{k-p-2}]
        Pz = np.empty(n)
        hist = np.zeros(d + 2)  # the plant's own input history [u_{k-1}, u_{k-2}, ..., u_{k-d-2}]
        representable = d <= p or (d == p + 1 and gamma2 == 0.0)
        theta_true = np.zeros(n)
        P_inv = np.zeros((1, 1))
        err = np.zeros(1)
        if FULL:
            theta_true[0] = phi
            if d + 1 < n:
                theta_true[d + 1] = gamma1
            if d + 2 < n:
                theta_true[d + 2] = gamma2
            P_inv = np.zeros((n, n))
            for j in range(n):
                P_inv[j, j] = 1.0 / p0
            err = np.empty(n)

        threshold = settle_tol * abs(x0) if x0 != 0.0 else settle_tol
        alive, non_finite = True, False
        diverge_step, last_violation, n_projection, n_rise = -1, -1, 0, 0
        peak_x, peak_u, final_x, max_rise, V_prev, theta_error = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        x = x0
        for k in range(n_steps):
            s = 0.0
            for i in range(1, p + 2):
                s += beta[i] * zeta[i]
            eta = x + s  # (8), with beta_hat_{k-1}
            projected = False
            if k > k0:
                for i in range(n):  # P_{k-1} zeta_{k-1}
                    acc = 0.0
                    for j in range(n):
                        acc += P[i, j] * zeta[j]
                    Pz[i] = acc
                den = 1.0
                for i in range(n):
                    den += zeta[i] * Pz[i]
                for i in range(n):  # (18)
                    for j in range(n):
                        P[i, j] -= Pz[i] * Pz[j] / den
                for i in range(n):  # (17) before L, with P_k zeta = P_{k-1} zeta / den
                    rls[i] = theta[i] + (Pz[i] / den) * eta
                projected = project(rls, theta, phi_min, gamma_min)  # (19), (21), (22)
                betas(theta, beta)
                if FULL:
                    for i in range(n):  # P_k^-1 = P_{k-1}^-1 + zeta zeta'
                        for j in range(n):
                            P_inv[i, j] += zeta[i] * zeta[j]
            s = 0.0
            for i in range(1, p + 2):
                s += beta[i] * zeta[i]
            eta_hat = x + s  # (9)
            u = -theta[0] * eta_hat / beta[0]  # (15)
            if record:
                x_out[k] = x
                u_out[k] = u

            # Metrics, with the engine's divergence rule: freeze at the first |x| > bound or non-finite.
            finite = np.isfinite(x) and np.isfinite(u)
            for j in range(n):
                if not np.isfinite(theta[j]):
                    finite = False
            abs_x = abs(x)
            if not finite or abs_x > bound:
                alive = False
                diverge_step = k
                non_finite = not finite
                if np.isfinite(x):
                    peak_x = max(peak_x, abs_x)
                    final_x = abs_x
                break
            if abs_x > threshold:
                last_violation = k
            peak_x = max(peak_x, abs_x)
            peak_u = max(peak_u, abs(u))
            final_x = abs_x
            if projected:
                n_projection += 1
            if FULL:
                for i in range(n):
                    err[i] = theta_true[i] - theta[i]
                if representable:
                    V = 0.0  # (24)
                    for i in range(n):
                        acc = 0.0
                        for j in range(n):
                            acc += P_inv[i, j] * err[j]
                        V += err[i] * acc
                    rise = V - V_prev
                    if k > 0 and rise > LYAPUNOV_RISE_RTOL * V_prev:
                        n_rise += 1
                        max_rise = max(max_rise, rise)
                    V_prev = V
                acc = 0.0
                for i in range(n):
                    acc += err[i] * err[i]
                theta_error = np.sqrt(acc)

            for j in range(n - 1, 1, -1):  # zeta_k (6)
                zeta[j] = zeta[j - 1]
            zeta[0] = x
            zeta[1] = u
            for j in range(d + 1, 0, -1):
                hist[j] = hist[j - 1]
            hist[0] = u
            x = phi * x + gamma1 * hist[d] + gamma2 * hist[d + 1]  # plant (5)

        settle_step = last_violation + 1 if (alive and last_violation + 1 < n_steps) else -1
        if alive:
            outcome = CONVERGED if settle_step >= 0 else NOT_SETTLED
        else:
            outcome = NON_FINITE if non_finite else DIVERGED
        peak_ratio = peak_x / abs(x0) if x0 != 0.0 else 0.0
        if not (FULL and representable):
            n_rise, max_rise, theta_error = -1, 0.0, -1.0
        return (
            settle_step,
            peak_x,
            peak_u,
            final_x,
            peak_ratio,
            diverge_step,
            outcome,
            n_projection,
            n_rise,
            max_rise,
            theta_error,
        )

    @numba.njit(parallel=True, error_model="numpy", cache=False)
    def run_batch(phi, gamma1, gamma2, d, p, x0, phi_min, gamma_min, p0, k0, n_steps, settle_tol, bound, keep):
        """Every draw's metrics, and with ``keep`` its x and u, ``(m, n_steps)`` each (else ``(m, 0)``)."""
        m = phi.shape[0]
        settle = np.empty(m, np.int64)
        peak_x, peak_u, final_x, ratio = np.empty(m), np.empty(m), np.empty(m), np.empty(m)
        diverge, outcome = np.empty(m, np.int64), np.empty(m, np.int8)
        n_proj, n_rise = np.empty(m, np.int64), np.empty(m, np.int64)
        max_rise, theta_err = np.empty(m), np.empty(m)
        length = n_steps if keep else 0
        x, u = np.full((m, length), np.nan), np.full((m, length), np.nan)
        for i in numba.prange(m):
            r = run_draw(
                phi[i],
                gamma1[i],
                gamma2[i],
                d[i],
                p[i],
                x0[i],
                phi_min[i],
                gamma_min[i],
                p0[i],
                k0[i],
                n_steps,
                settle_tol,
                bound,
                x[i],
                u[i],
            )
            settle[i], peak_x[i], peak_u[i], final_x[i], ratio[i] = r[0], r[1], r[2], r[3], r[4]
            diverge[i], outcome[i], n_proj[i], n_rise[i], max_rise[i], theta_err[i] = (
                r[5],
                r[6],
                r[7],
                r[8],
                r[9],
                r[10],
            )
        metrics = (settle, peak_x, peak_u, final_x, ratio, diverge, outcome, n_proj, n_rise, max_rise, theta_err)
        return metrics, x, u

    return run_draw, run_batch


def _numba_args(columns: dict):
    """The columns numba takes, as writeable C arrays (a read-only array would be a second numba signature)."""
    kinds = (
        ("phi", np.float64),
        ("gamma1", np.float64),
        ("gamma2", np.float64),
        ("d", np.int64),
        ("p", np.int64),
        ("x0", np.float64),
        ("phi_min", np.float64),
        ("gamma_min", np.float64),
        ("P0", np.float64),
        ("k0", np.int64),
    )
    return tuple(np.require(columns[name], dtype, ("C", "W")) for name, dtype in kinds)


def numba_batch(
    columns: dict, n_steps: int, *, settle_tol: float = 1e-3, divergence_bound: float = 1e12, full: bool = True
) -> dict[str, np.ndarray]:
    """The engine's per-draw metrics (``METRICS``) for every draw of ``columns``, by numba's prange loop."""
    _, run_batch = _numba_kernels(bool(full))
    out, _, _ = run_batch(*_numba_args(columns), int(n_steps), float(settle_tol), float(divergence_bound), False)
    return dict(zip(METRICS, out, strict=True))


def numba_trajectory(columns: dict, i: int, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """x_k and u_k of draw ``i`` by the numba loop (serial; NaN after a divergence freeze)."""
    run_draw, _ = _numba_kernels(True)
    x, u = np.full(n_steps, np.nan), np.full(n_steps, np.nan)
    args = [a[i] for a in _numba_args(columns)]
    run_draw(*args, int(n_steps), 1e-3, 1e12, x, u)
    return x, u


def numba_trajectories(columns: dict, n_steps: int, *, full: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """x and u of every draw, ``(n_draws, n_steps)`` each, by numba's prange loop (NaN after a divergence
    freeze); ``full`` adds the Lyapunov work (P^-1 and V (24) every step), as for ``numba_batch``."""
    _, run_batch = _numba_kernels(bool(full))
    _, x, u = run_batch(*_numba_args(columns), int(n_steps), 1e-3, 1e12, True)
    return x, u


def max_relative_difference(a, b) -> float:
    """max_k |a_k - b_k| / max_k |b_k|."""
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(b))), np.finfo(float).tiny))


def well_behaved(columns: dict, n_steps: int, candidates, count: int, cutoff: float = 1e3) -> list[int]:
    """The first ``count`` draws among ``candidates`` whose reference run stays below ``cutoff |x0|``.

    Past a large transient the regulator's trajectory depends on rounding (see tests/test_kernel.py), so
    implementations are compared where their own arithmetic is well conditioned.
    """
    chosen = []
    for i in candidates:
        ref = reference_run(columns, int(i), n_steps)
        if np.all(np.abs(ref["x"]) < cutoff * abs(columns["x0"][i])):
            chosen.append(int(i))
        if len(chosen) == count:
            break
    return chosen
