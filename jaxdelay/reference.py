"""A plain-numpy loop reference: one draw, one step at a time, written straight from the paper.

Slow and obvious on purpose: it is the oracle the JAX kernel is tested against. It shares no code with
the package, and imports nothing of it (tests/test_layout.py checks): beta comes from the closed form (13)
with powers of phi_hat (the kernel uses a recurrence), P_k zeta is a second matrix-vector product as (17)
writes it, every vector has exactly p + 3 entries, and the paper's theta_hat_0 and the input checks are
its own. The options beyond the paper are independent of the kernel's too: the ``P^-1``-metric projection
is a primal active-set method (the kernel runs a dual one) and the U-D form of (18) a textbook loop with
its own factorization of P0.

Two stresses run here too, from their definitions (``jaxdelay.loop.stresses`` states them): packet delays
that vary, as a receiver that handles each packet's arrival event, and an additive disturbance computed from
its formula. The random parts (jitter's packet delays, the disturbance's ``r_k``) are arguments: the
reference draws nothing.

The higher-order plants (``sample_plant``) are built by series connection of state-space sections and sampled
through the eigendecomposition of A, where the package writes the cascade's matrix out and takes Van Loan's
matrix exponential; the two stresses above run on the first-order plant only.
"""

from __future__ import annotations

import numbers

import numpy as np

__all__ = [
    "THETA0_PHI",
    "THETA0_PSI",
    "betas",
    "factorize",
    "project",
    "project_metric",
    "psis",
    "ramp_delays",
    "sample_plant",
    "simulate",
    "ud_update",
]

#: The paper's initial estimate (Section 4): ``theta_hat_0 = [0.1, 0.4, ..., 0.4]``.
THETA0_PHI, THETA0_PSI = 0.1, 0.4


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


def project_metric(theta, P, phi_min, gamma_min):
    """The ``P^-1``-metric projection of ``theta`` onto ``K = {phi >= phi_min, psi_j >= 0, sum psi >= gamma_min}``.

    A primal active-set method (Nocedal and Wright, Algorithm 16.3): from a feasible point, minimise over
    the working set W held as equalities (``x = t + P A_W' lambda``, ``A_W P A_W' lambda = c_W - A_W t``, no
    inverse of P), step as far toward that minimiser as feasibility allows, add the constraint that
    blocks, drop the one with the most negative multiplier; stop at a KKT point. ``theta`` in K is
    returned unchanged, and so is one that violates a constraint by less than 1e-13 relative (the slack
    of a constraint an earlier step made active is rounding, as in ``jaxdelay.model.metric_projection``).
    Where P is not positive definite (the covariance form of (18) loses definiteness
    past a large transient, see ``rls_factored``) there is no ``P^-1`` metric: the result is NaN.
    """
    t = np.array(theta, dtype=np.float64)
    n = t.size
    A = np.vstack([np.eye(n), np.r_[0.0, np.ones(n - 1)]])
    c = np.r_[phi_min, np.zeros(n - 1), gamma_min]
    if np.all(A @ t - c >= -1e-13 * (np.abs(c) + np.abs(A) @ np.abs(t))):
        return t
    try:
        np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        return np.full(n, np.nan)
    x = np.r_[max(t[0], phi_min), np.maximum(t[1:], 0.0)]  # feasible start: clip, then lift the sum
    working = [0] if t[0] <= phi_min else []
    shortfall = gamma_min - np.sum(x[1:])
    if shortfall > 0:
        x[1:] += shortfall / (n - 1)
        working.append(n)
    else:
        working += [j for j in range(1, n) if x[j] == 0.0]
    for _ in range(50 * n):
        AW = A[working]
        lam = np.linalg.solve(AW @ P @ AW.T, c[working] - AW @ t) if working else np.zeros(0)
        target = t + P @ AW.T @ lam
        direction = target - x
        rate = A @ direction
        room = A @ x - c
        # A constraint in the span of the working rows cannot block in exact arithmetic (the direction lies
        # in their null space); where P is near singular rounding makes it look as if it did, and adding it
        # would cycle. Such rows are skipped (A's rows are 0/1, so the rank test is exact).
        blocking = [
            i
            for i in range(n + 1)
            if i not in working
            and rate[i] < 0
            and room[i] < -rate[i]
            and np.linalg.matrix_rank(A[working + [i]]) > len(working)
        ]
        if not blocking:
            x = target
            if lam.size and lam.min() < 0:
                working.pop(int(np.argmin(lam)))
                continue
            for i in working:  # the bounds held as equalities, exactly
                if i < n:
                    x[i] = c[i]
            return x
        ratios = [-room[i] / rate[i] for i in blocking]
        x = x + min(ratios) * direction
        working.append(blocking[int(np.argmin(ratios))])
    raise RuntimeError("the active-set method did not terminate")


def ud_update(U, d, z):
    """Bierman's U-D form of (18) for unit measurement weight: ``(P_k z, U_k, d_k)`` from ``P_{k-1} = U diag(d) U'``."""
    U, d = U.copy(), d.copy()
    n = d.size
    f = U.T @ z
    v = d * f
    gain = np.zeros(n)
    alpha = 1.0
    for j in range(n):
        alpha_prev = alpha
        alpha = alpha_prev + f[j] * v[j]
        d[j] *= alpha_prev / alpha
        for i in range(j):
            u_old = U[i, j]
            U[i, j] = u_old - gain[i] * f[j] / alpha_prev
            gain[i] += u_old * v[j]
        gain[j] = v[j]
    return gain / alpha, U, d


def factorize(P):
    """``(U, d)`` with ``P = U diag(d) U'``, ``U`` unit upper triangular, for a symmetric positive-definite ``P``.

    The textbook recursion from the last column backwards: ``d_j = P_jj - sum_{k>j} d_k U_jk^2`` and
    ``U_ij = (P_ij - sum_{k>j} d_k U_ik U_jk) / d_j`` for ``i < j``.
    """
    P = np.array(P, dtype=np.float64)
    n = P.shape[0]
    U, d = np.eye(n), np.zeros(n)
    for j in range(n - 1, -1, -1):
        d[j] = P[j, j] - sum(d[k] * U[j, k] ** 2 for k in range(j + 1, n))
        if not d[j] > 0.0:
            raise ValueError("P0 must be positive definite")
        for i in range(j):
            U[i, j] = (P[i, j] - sum(d[k] * U[i, k] * U[j, k] for k in range(j + 1, n))) / d[j]
    return U, d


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


def ramp_delays(start, end, n_steps):
    """The delay ramp's packet delays: ``start + round((end - start) j / (n_steps - 1))``, halves up."""
    last = max(n_steps - 1, 1)
    return [int(np.floor(start + (end - start) * j / last + 0.5)) for j in range(n_steps)]


def sample_plant(a, b, tau, T, poles=(), zeros=None):
    """A higher-order plant sampled by zero-order hold with the fractional delay: ``(plant, d)`` with
    ``plant = (Phi, gamma1, gamma2, c)`` for ``simulate``.

    The plant is ``G(s) = b / (s - a) * prod_i (1 - s / zeros[i]) / (1 - s / poles[i])`` (``zeros[i]`` None:
    no zero in section i), realised as the series connection u -> section m -> ... -> section 1 -> (4), each
    section ``w' = p w + beta s``, ``out = w + e s`` with ``e = p / z`` (0 without a zero) and ``beta = -p (1 - e)``;
    the state is ``[x, w_1, ..., w_m]`` and ``y = x``. With ``tau = d T + eps``: ``Phi = exp(A T)``,
    ``gamma1 = int_0^(T-eps) exp(A s) ds B``, ``gamma2 = exp(A (T-eps)) int_0^eps exp(A s) ds B``, each from
    ``A = V diag(lambda) V^-1``, so the eigenvalues ``a, poles`` must be distinct.
    """
    poles = [float(p) for p in poles]
    zeros = [None] * len(poles) if zeros is None else list(zeros)
    if len(zeros) != len(poles):
        raise ValueError(f"zeros must have one entry (a number or None) per pole, got {zeros!r}")
    eigenvalues = np.array([a, *poles], dtype=np.float64)
    gaps = np.abs(eigenvalues[:, None] - eigenvalues[None, :]) + np.eye(eigenvalues.size)
    if np.any(gaps < 1e-6 * np.abs(eigenvalues).max()):
        raise ValueError(f"the poles a, {poles} must be distinct (the reference diagonalises A)")
    # The chain from u to the input of (4), built from its last section forwards.
    A, B, C, D = np.zeros((0, 0)), np.zeros(0), np.zeros(0), 1.0
    for p, z in reversed(list(zip(poles, zeros, strict=True))):
        e = 0.0 if z is None else p / z
        beta = -p * (1.0 - e)
        m = B.size
        A = np.block([[np.array([[p]]), beta * C[None, :]], [np.zeros((m, 1)), A]])
        B = np.r_[beta * D, B]
        C = np.r_[1.0, e * C]
        D = e * D
    m = B.size
    A = np.block([[np.array([[a]]), b * C[None, :]], [np.zeros((m, 1)), A]])
    B = np.r_[b * D, B]
    c = np.r_[1.0, np.zeros(m)]
    lam, V = np.linalg.eig(A)
    V_inv = np.linalg.inv(V)

    def exp_A(h):
        return (V * np.exp(lam * h)) @ V_inv

    def hold(h):  # int_0^h exp(A s) ds B, each mode's integral h expm1(lambda h) / (lambda h)
        z = lam * h
        safe = np.where(z == 0, 1.0, z)
        return (V * (h * np.where(z == 0, 1.0, np.expm1(safe) / safe))) @ (V_inv @ B)

    d = int(np.floor(tau / T + 1e-12))
    eps = max(tau - d * T, 0.0)
    plant = (exp_A(T).real, hold(T - eps).real, (exp_A(T - eps) @ hold(eps)).real, c)
    return plant, d


def simulate(
    phi,
    gamma1,
    gamma2,
    d,
    p,
    x0,
    n_steps,
    *,
    phi_min,
    gamma_min,
    P0=5.0,
    theta0=None,
    nominal=None,
    k0=0,
    projection="paper",
    rls="covariance",
    project_theta0=True,
    packet_delays=None,
    disturbance=None,
    disturbance_r=None,
    disturbance_on="input",
    plant=None,
):
    """Run the closed loop of one draw for ``n_steps`` steps.

    ``packet_delays``: the delay ``d_j`` of each command's packet (``n_steps`` whole numbers >= 0), or None
    (the plant's d for every packet, the paper's plant). The actuator holds the newest command received
    (largest send index), a packet older than the held one is dropped, and the plant (5) takes the held inputs
    in place of ``u_{k-d}`` and ``u_{k-d-1}``. ``disturbance = (const, sine, freq, random, T)``: ``e_k = const +
    sine sin(freq k T) + random r_k`` with ``r_k = disturbance_r[k]``, added to the plant through ``gamma1 +
    gamma2`` (``disturbance_on = "input"``) or as it is (``"state"``).

    ``projection`` (``"paper"`` or ``"metric"``) and ``rls`` (``"covariance"`` or ``"ud"``) as in
    ``jaxdelay.RegulatorConfig``; for ``rls="ud"`` the returned ``P`` is ``U diag(d) U'``.
    ``nominal = (a, b, T)`` (instead of ``theta0``) starts from the nominal plant ``xdot = a x + b u``:
    ``phi_hat = exp(a T)`` and every psi entry ``b int_0^T exp(a s) ds / (p + 2)``. ``project_theta0=False``
    starts from ``theta0`` itself, L acting only for ``k > k0`` as (17) writes it. ``plant = (Phi, gamma1, gamma2,
    c)`` (``sample_plant``; ``phi``, ``gamma1``, ``gamma2`` then None) runs a higher-order plant
    ``z[k+1] = Phi z[k] + gamma1 u[k-d] + gamma2 u[k-d-1]`` instead of (5), from ``z_0 = x0 c / (c' c)``, and the
    regulator measures ``x = c' z``.

    Returns a dict of numpy arrays indexed by step k: ``x``, ``u``, ``eta``, ``eta_hat``,
    ``theta_hat``, ``estimate`` (the RLS estimate (17) before L) and ``zeta`` (shape ``(n_steps, p + 3)``),
    ``P`` (shape ``(n_steps, p + 3, p + 3)``) and
    ``projected`` (L changed the RLS estimate at step k); with ``packet_delays`` also ``applied`` (the input
    the actuator held at step k) and ``dropped`` (the send indices of the packets dropped on arrival).
    """
    if plant is not None:
        if (phi, gamma1, gamma2) != (None, None, None):
            raise ValueError("give the plant (5) as phi, gamma1, gamma2 or a higher-order plant, not both")
        if packet_delays is not None or disturbance is not None:
            raise ValueError("packet_delays and disturbance run on the first-order plant (5) only, not with plant")
        Phi, g1, g2, c = (np.asarray(v, dtype=np.float64) for v in plant)
        z = x0 * c / (c @ c)
        phi = gamma1 = gamma2 = 0.0  # (5) does not run; _check still checks everything else
    _check(phi, gamma1, gamma2, d, p, x0, n_steps, phi_min, gamma_min, P0, theta0, k0, projection, rls)
    _check_stresses(packet_delays, disturbance, disturbance_r, disturbance_on, n_steps)
    _check_start(theta0, nominal, project_theta0)
    n = p + 3
    P = P0 * np.eye(n) if np.ndim(P0) == 0 else np.array(P0, dtype=np.float64)
    if nominal is not None:
        a, b, T = nominal
        gain = b * T if a == 0 else b * np.expm1(a * T) / a  # int_0^T b exp(a s) ds
        theta0 = [np.exp(a * T)] + [gain / (p + 2)] * (p + 2)
    elif theta0 is None:
        theta0 = [THETA0_PHI] + [THETA0_PSI] * (p + 2)
    if rls == "ud":
        U, dd = factorize(P)

    def L(theta, P):
        return (
            project(theta, phi_min, gamma_min)
            if projection == "paper"
            else project_metric(theta, P, phi_min, gamma_min)
        )

    theta_hat = L(theta0, P) if project_theta0 else np.array(theta0, dtype=np.float64)
    beta = betas(theta_hat)
    u_past = {}  # u_past[j] = u_j; inputs before step 0 are zero
    x = float(x0)
    out = {name: [] for name in ("x", "u", "eta", "eta_hat", "theta_hat", "estimate", "zeta", "P", "projected")}
    held, held_before, arrivals, applied, dropped = -1, 0.0, {}, [], []  # held: send index of the held command
    zeta_prev = np.zeros(n)

    def u_at(j):
        return u_past.get(j, 0.0)

    for k in range(n_steps):
        eta = x + sum(beta[i] * u_at(k - i) for i in range(1, p + 2))  # (8), beta_hat_{k-1}
        projected = False
        estimate = theta_hat
        if k > k0:
            if rls == "ud":
                gain, U, dd = ud_update(U, dd, zeta_prev)
                P = U @ np.diag(dd) @ U.T
            else:
                Pz = P @ zeta_prev
                P = P - np.outer(Pz, Pz) / (1.0 + zeta_prev @ Pz)  # (18)
                gain = P @ zeta_prev
            estimate = theta_hat + gain * eta  # (17), argument of L
            theta_hat = L(estimate, P)
            projected = bool(np.any(theta_hat != estimate))
            beta = betas(theta_hat)
        eta_hat = x + sum(beta[i] * u_at(k - i) for i in range(1, p + 2))  # (9)
        u = -theta_hat[0] * eta_hat / beta[0]  # (15)
        u_past[k] = u
        zeta_prev = np.array([x] + [u_at(k - i) for i in range(p + 2)])  # zeta_k (6)
        for name, value in (
            ("x", x),
            ("u", u),
            ("eta", eta),
            ("eta_hat", eta_hat),
            ("theta_hat", theta_hat.copy()),
            ("estimate", estimate.copy()),
            ("zeta", zeta_prev),
            ("P", P.copy()),
            ("projected", projected),
        ):
            out[name].append(value)
        if plant is not None:  # the vector form of (5); the stresses run on the first-order plant only
            z = Phi @ z + g1 * u_at(k - d) + g2 * u_at(k - d - 1)
            x = c @ z
            continue
        if packet_delays is None:
            x_next = phi * x + gamma1 * u_at(k - d) + gamma2 * u_at(k - d - 1)  # plant (5)
        else:
            arrivals.setdefault(k + int(packet_delays[k]), []).append(k)
            for j in sorted(arrivals.pop(k, []), reverse=True):  # the packets that land at step k, newest first
                if j > held:
                    held = j
                else:  # older than the one held: never applied
                    dropped.append(j)
            now = u_at(held) if held >= 0 else 0.0
            x_next = phi * x + gamma1 * now + gamma2 * held_before  # (5) with the held inputs
            held_before = now
            applied.append(now)
        if disturbance is not None:
            const, sine, freq, random, T = disturbance
            e = const + sine * np.sin(freq * (k * T)) + random * (0.0 if disturbance_r is None else disturbance_r[k])
            x_next = x_next + (gamma1 + gamma2 if disturbance_on == "input" else 1.0) * e
        x = x_next
    result = {name: np.array(values) for name, values in out.items()}
    if packet_delays is not None:
        result.update(applied=np.array(applied), dropped=np.array(sorted(dropped), dtype=np.int64))
    return result


def _check_stresses(packet_delays, disturbance, disturbance_r, disturbance_on, n_steps):
    if packet_delays is not None:
        delays = np.asarray(packet_delays)
        if delays.shape != (n_steps,) or not np.issubdtype(delays.dtype, np.integer) or np.any(delays < 0):
            raise ValueError(f"packet_delays must be {n_steps} whole numbers >= 0, got {packet_delays!r}")
    if disturbance is not None:
        if np.shape(disturbance) != (5,) or not np.all(np.isfinite(disturbance)):
            raise ValueError(f"disturbance must be (const, sine, freq, random, T), finite, got {disturbance!r}")
        if disturbance[3] != 0 and np.shape(disturbance_r) != (n_steps,):
            raise ValueError(f"a random disturbance needs disturbance_r, {n_steps} numbers in [-1, 1)")
    if disturbance_on not in ("input", "state"):
        raise ValueError(f"disturbance_on must be 'input' or 'state', got {disturbance_on!r}")


def _check_start(theta0, nominal, project_theta0):
    if nominal is not None:
        if theta0 is not None:
            raise ValueError("give theta0 or nominal, not both")
        if np.shape(nominal) != (3,) or not np.all(np.isfinite(nominal)) or not (nominal[1] > 0 and nominal[2] > 0):
            raise ValueError(f"nominal must be (a, b, T), finite, with b > 0 and T > 0, got {nominal!r}")
    if not isinstance(project_theta0, bool):
        raise ValueError(f"project_theta0 must be True or False, got {project_theta0!r}")


def _check(phi, gamma1, gamma2, d, p, x0, n_steps, phi_min, gamma_min, P0, theta0, k0, projection, rls):
    """The reference's own input checks: ``ValueError`` naming the argument."""
    for name, value in (("phi", phi), ("gamma1", gamma1), ("gamma2", gamma2), ("x0", x0)):
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not np.isfinite(value):
            raise ValueError(f"{name} must be a finite real number, got {value!r}")
    for name, value, low in (("d", d, 0), ("p", p, 0), ("k0", k0, 0), ("n_steps", n_steps, 1)):
        if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
            raise ValueError(f"{name} must be a whole number >= {low}, got {value!r}")
    for name, value in (("phi_min", phi_min), ("gamma_min", gamma_min)):
        if not (isinstance(value, numbers.Real) and np.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    if np.ndim(P0) == 0:
        if not (np.isfinite(P0) and P0 > 0):
            raise ValueError(f"P0 must be > 0 (a scalar, meaning P0 I) or a (p + 3)-square matrix, got {P0!r}")
    elif np.shape(P0) != (p + 3, p + 3) or not np.array_equal(np.asarray(P0), np.asarray(P0).T):
        raise ValueError(f"P0 must be a symmetric ({p + 3}, {p + 3}) matrix, got shape {np.shape(P0)}")
    if theta0 is not None and (np.shape(theta0) != (p + 3,) or not np.all(np.isfinite(theta0))):
        raise ValueError(f"theta0 must be {p + 3} finite numbers, got {theta0!r}")
    if projection not in ("paper", "metric"):
        raise ValueError(f"projection must be 'paper' or 'metric', got {projection!r}")
    if rls not in ("covariance", "ud"):
        raise ValueError(f"rls must be 'covariance' or 'ud', got {rls!r}")
