"""A plain-numpy loop reference: one draw, one step at a time, written straight from the paper.

Slow and obvious on purpose: it is the oracle the JAX kernel is tested against. It shares no code with
the kernel: beta comes from the closed form (13) with powers of phi_hat (the kernel uses a recurrence),
P_k zeta is a second matrix-vector product as (17) writes it, and every vector has exactly p + 3 entries.
"""

from __future__ import annotations

import numpy as np

from jaxdelay.config import PAPER_THETA0_PHI, PAPER_THETA0_PSI


def project(theta, phi_min, gamma_min):
    """L of (19), (21), (22) on an unpadded ``[phi_hat, psi_hat_0 .. psi_hat_{p+1}]``."""
    out = np.array(theta, dtype=np.float64)
    if out[0] <= phi_min:  # (19)
        out[0] = phi_min
    psi = out[1:]
    if np.all(psi <= 0.0):  # (22)
        psi[:] = gamma_min / len(psi)
    else:  # (21)
        psi[psi <= 0.0] = 0.0
    return out


def betas(theta):
    """beta_hat_0 .. beta_hat_{p+1} by the closed form (13)."""
    phi, psi = theta[0], theta[1:]
    top = len(psi) - 1  # p + 1
    beta = np.empty(top + 1)
    beta[0] = sum(phi ** (-j) * psi[j] for j in range(top + 1))
    for i in range(1, top + 1):
        beta[i] = sum(phi ** (-j + i - 1) * psi[j] for j in range(i, top + 1))
    return beta


def psis(phi, beta):
    """psi_hat from beta_hat by (12) (the map that (13) inverts)."""
    top = len(beta) - 1
    psi = np.empty(top + 1)
    psi[0] = beta[0] - beta[1]
    for i in range(1, top):
        psi[i] = phi * beta[i] - beta[i + 1]
    psi[top] = phi * beta[top]
    return psi


def simulate(phi, gamma1, gamma2, d, p, x0, n_steps, *, phi_min, gamma_min, P0=5.0, theta0=None, k0=0):
    """Run the closed loop of one draw for ``n_steps`` steps.

    Returns a dict of numpy arrays indexed by step k: ``x``, ``u``, ``eta``, ``eta_hat``,
    ``theta_hat`` and ``zeta`` (shape ``(n_steps, p + 3)``), ``P`` (shape ``(n_steps, p + 3, p + 3)``) and
    ``projected`` (L changed the RLS estimate at step k).
    """
    n = p + 3
    P = P0 * np.eye(n) if np.ndim(P0) == 0 else np.array(P0, dtype=np.float64)
    if theta0 is None:
        theta0 = [PAPER_THETA0_PHI] + [PAPER_THETA0_PSI] * (p + 2)
    theta_hat = project(theta0, phi_min, gamma_min)
    beta = betas(theta_hat)
    u_past = {}  # u_past[j] = u_j; inputs before step 0 are zero
    x = float(x0)
    out = {name: [] for name in ("x", "u", "eta", "eta_hat", "theta_hat", "zeta", "P", "projected")}
    zeta_prev = np.zeros(n)

    def u_at(j):
        return u_past.get(j, 0.0)

    for k in range(n_steps):
        eta = x + sum(beta[i] * u_at(k - i) for i in range(1, p + 2))  # (8), beta_hat_{k-1}
        projected = False
        if k > k0:
            Pz = P @ zeta_prev
            P = P - np.outer(Pz, Pz) / (1.0 + zeta_prev @ Pz)  # (18)
            rls = theta_hat + P @ zeta_prev * eta  # (17), argument of L
            theta_hat = project(rls, phi_min, gamma_min)
            projected = bool(np.any(theta_hat != rls))
            beta = betas(theta_hat)
        eta_hat = x + sum(beta[i] * u_at(k - i) for i in range(1, p + 2))  # (9)
        u = -theta_hat[0] * eta_hat / beta[0]  # (15)
        u_past[k] = u
        zeta_prev = np.array([x] + [u_at(k - i) for i in range(p + 2)])  # zeta_k (6)
        for name, value in (("x", x), ("u", u), ("eta", eta), ("eta_hat", eta_hat),
                            ("theta_hat", theta_hat.copy()), ("zeta", zeta_prev), ("P", P.copy()),
                            ("projected", projected)):
            out[name].append(value)
        x = phi * x + gamma1 * u_at(k - d) + gamma2 * u_at(k - d - 1)  # plant (5)
    return {name: np.array(values) for name, values in out.items()}
