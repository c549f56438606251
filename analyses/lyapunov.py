"""Lemma 1's monotone V: how often, by how much and where V (24) rises, and whether that stops convergence.

Lemma 1 needs (27): that L does not increase V = (theta - theta_hat)' P^-1 (theta - theta_hat). The paper's L
clips components (19), (21) or resets them (22): a Euclidean projection onto a box, which gives (26) but not
(27), because P_k^-1 is no multiple of the identity once the estimator has seen data.

1. Random draws around the paper's example (p ~ 1..10, d ~ 0..p, ``_common.AROUND_PAPER``), full trajectories
   from ``jd.simulate``: per draw, whether and by how much V rose (relative to V_{k-1}, above 1e-9), whether
   every rise was on a step where L acted (``Trajectory.projected``), whether V ever exceeded V_0 (the bound
   Lemma 1 derives boundedness from), and the converged rate with and without rises.
2. The smallest counterexample: a search over small round plants with p = d = 0 for the earliest rise,
   then that step written out number by number from ``jd.reference.simulate``.
3. Do rises stop convergence? The draws that fail inside Assumptions 1-3 are run again in a numpy loop in
   which L is replaced by the projection in the P_k^-1 metric (the one (27) needs), next to the paper's L.

    python analyses/lyapunov.py [--quick] [--out DIR]
"""

from __future__ import annotations

import itertools

import numpy as np
from matplotlib.figure import Figure

import jaxdelay as jd
from jaxdelay import reference

import _common as C

REL = 1e-9  # the package's threshold for a rise (n_lyapunov_increase)
#: Theorem 1 counterexamples inside Assumptions 1-3 pinned in tests/test_properties.py:
#: (phi, gamma1, gamma2, d), p, x0, P0. They need the package's defaults: phi_min = 0.5 with the paper's
#: theta0 passed through L at k = 0 (at phi_min = 0.05 all five converge; analyses/defaults.py).
PINNED = {
    "integrator-gain-5": ((1.0, 5.0, 0.0, 0), 0, 5.0, 5.0),
    "stable-phi-at-phi_min": ((0.5, 10.0, 0.0, 0), 0, 0.5, 5.0),
    "stable-gain-12": ((0.6, 12.0, 0.0, 0), 0, 0.01, 30.0),
    "d1-p4-unstable-plant": ((1.45, 0.3, 0.0, 1), 4, -1.0, 5.0),
    "d1-p3-unstable-zero": ((0.58, 19.0, 50.0, 1), 3, 0.001, 5.0),
}


def rises(V: np.ndarray) -> np.ndarray:
    """``[..., k-1]`` is True where V_k > V_{k-1} (1 + REL), k >= 1."""
    with np.errstate(invalid="ignore"):
        return np.diff(V, axis=-1) > REL * np.abs(V[..., :-1])


def random_draws(rng, n: int) -> dict:
    p = rng.integers(1, 11, n)
    d = np.array([rng.integers(0, q + 1) for q in p])
    a, b = rng.uniform(0, 1, n), rng.uniform(5, 25, n)
    frac, x0 = rng.uniform(0, 1, n), rng.uniform(-5, 5, n)
    return dict(p=p, d=d, a=a, b=b, tau=(d + frac) * C.T, x0=x0)


def census(run, rng, n_draws: int, n_steps: int, batch: int):
    """Part 1: per-draw rise statistics over random draws with d <= p."""
    draws = random_draws(rng, n_draws)
    keys = ("any", "n_rises", "n_proj", "off_proj", "max_rel", "max_over_V0", "ok", "first_rise", "blew_up")
    acc = {k: [] for k in keys}
    for start in range(0, n_draws, batch):
        idx = np.arange(start, start + batch) % n_draws  # a full batch every time: one compiled kernel
        plant = jd.discretize(draws["a"][idx], draws["b"][idx], draws["tau"][idx], C.T)
        config = jd.RegulatorConfig(
            p=draws["p"][idx], phi_min=jd.paper.PHI_MIN, gamma_min=jd.paper.GAMMA_MIN, P0=jd.paper.P0
        )
        tr = jd.simulate(plant, config, draws["x0"][idx], n_steps)
        keep = slice(0, min(batch, n_draws - start))
        V = tr.V[keep]
        up = rises(V)
        proj = tr.projected[keep, 1:]
        with np.errstate(invalid="ignore", divide="ignore"):
            rel = np.where(up, np.diff(V, axis=-1) / np.abs(V[:, :-1]), 0.0)
            over = np.nanmax(V, axis=-1) / V[:, 0]
        acc["any"].append(up.any(axis=-1))
        acc["n_rises"].append(up.sum(axis=-1))
        acc["n_proj"].append(tr.projected[keep].sum(axis=-1))
        acc["off_proj"].append((up & ~proj).sum(axis=-1))
        acc["max_rel"].append(rel.max(axis=-1))
        acc["max_over_V0"].append(over)
        acc["ok"].append(C.outcome_name(tr.x[keep]) == "converged")
        with np.errstate(invalid="ignore"):
            acc["blew_up"].append(~np.all(np.abs(tr.x[keep]) <= 1e12, axis=-1))
        acc["first_rise"].append(np.where(up.any(axis=-1), np.argmax(up, axis=-1) + 1, -1))
    r = {k: np.concatenate(v) for k, v in acc.items()}
    run.report(
        "census_setup",
        {
            "n_draws": n_draws,
            "n_steps": n_steps,
            "p": "1..10",
            "d": "0..p",
            "rise": f"V_k > V_(k-1) (1 + {REL:g})",
            "settle_tol": C.SETTLE_TOL,
        },
    )
    run.report("draws_with_a_rise", C.rate_of(r["any"]), C.fmt_rate(C.rate_of(r["any"])))
    run.report("rises_off_projected_steps", int(r["off_proj"].sum()))
    run.report("rise_steps_total", int(r["n_rises"].sum()))
    run.report("projected_steps_total", int(r["n_proj"].sum()))
    rel = r["max_rel"][r["any"]]
    run.report(
        "largest_relative_rise_per_draw",
        {"median": C.quantiles(rel)[0], "p90": C.quantiles(rel)[1], "max": float(rel.max()) if rel.size else None},
    )
    run.report(
        "draws_with_V_above_V0",
        C.rate_of(r["max_over_V0"] > 1 + REL),
        C.fmt_rate(C.rate_of(r["max_over_V0"] > 1 + REL), 2),
    )
    run.report("max_V_over_V0", float(np.nanmax(r["max_over_V0"])))
    run.report("converged_with_rises", C.rate_of(r["ok"][r["any"]]), C.fmt_rate(C.rate_of(r["ok"][r["any"]]), 2))
    run.report("converged_without_rises", C.rate_of(r["ok"][~r["any"]]), C.fmt_rate(C.rate_of(r["ok"][~r["any"]]), 2))
    failed = ~r["ok"]
    run.report("failed_draws", int(failed.sum()))
    run.report("failed_draws_with_rises", int((failed & r["any"]).sum()))
    run.report("failed_draws_diverged", int((failed & r["blew_up"]).sum()))
    return r, draws


def census_figure(r):
    fig = Figure(figsize=(9.0, 4.0), layout="constrained")
    left, right = fig.subplots(1, 2)
    rel = r["max_rel"][r["any"]]
    if rel.size:
        bins = np.logspace(np.log10(max(rel.min(), 1e-9)), np.log10(max(rel.max(), 1e-8)), 30)
        left.hist(rel, bins=bins, color="C0")
        left.set_xscale("log")
    left.set_xlabel(r"largest rise $(V_k - V_{k-1}) / V_{k-1}$ of a draw")
    left.set_ylabel("draws")
    left.set_title(
        f"{rel.size} of {r['any'].size} draws have a rise; all on steps where L acted"
        if r["off_proj"].sum() == 0
        else f"{rel.size} draws with a rise",
        fontsize=9,
    )
    over = r["max_over_V0"]
    above = over[np.isfinite(over) & (over > 1 + REL)]
    if above.size:
        right.hist(np.log10(above), bins=30, color="C1")
        right.set_yscale("log")
    right.set_xlabel(r"$\log_{10}(\max_k V_k / V_0)$ of the draws where it is > 0")
    right.set_ylabel("draws (log scale)")
    right.set_title(f"V exceeds $V_0$ (the bound Lemma 1 uses) in {above.size} of {over.size} draws", fontsize=9)
    fig.suptitle("Lemma 1: V (24) along random draws, d <= p (paper settings)", fontsize=10)
    return fig


# --- part 2: the smallest counterexample ----------------------------------------------------------------


def smallest_counterexample(run, n_steps: int):
    grid = list(itertools.product([0.5, 1.0, 1.5, 2.0], [0.5, 1.0, 2.0, 5.0], [0.0, 1.0], [1.0, 2.0, 5.0], [1.0, 5.0]))
    phi, g1, g2, x0, P0 = (np.array(v) for v in zip(*grid, strict=True))
    tr = jd.simulate(
        jd.DiscretePlant(phi, g1, g2, 0),
        jd.RegulatorConfig(0, jd.paper.PHI_MIN, jd.paper.GAMMA_MIN, P0=P0),
        x0,
        n_steps,
    )
    up = rises(tr.V)
    first = np.where(up.any(axis=-1), np.argmax(up, axis=-1) + 1, 10**9)
    complexity = (g2 != 0) * 1.0 + np.abs(np.log2(phi)) + np.log2(g1 + 1) / 4 + np.log2(x0) / 4 + (P0 != 5)
    i = int(np.lexsort((complexity, first))[0])
    run.report(
        "search",
        {
            "candidates": len(grid),
            "with_rise": int(up.any(axis=-1).sum()),
            "earliest_first_rise_step": int(first.min()),
        },
    )
    plant = (float(phi[i]), float(g1[i]), float(g2[i]), 0)
    k = int(first[i])
    ref = reference.simulate(
        *plant, 0, float(x0[i]), k + 1, phi_min=jd.paper.PHI_MIN, gamma_min=jd.paper.GAMMA_MIN, P0=float(P0[i])
    )
    theta = np.array([plant[0], plant[1], plant[2]])
    P_k, P_prev = ref["P"][k], ref["P"][k - 1] if k >= 1 else None
    zeta, eta = ref["zeta"][k - 1], ref["eta"][k]
    before = ref["theta_hat"][k - 1]
    rls = before + P_k @ zeta * eta
    after = ref["theta_hat"][k]
    Pinv_prev, Pinv = np.linalg.inv(P_prev), np.linalg.inv(P_k)

    def V(th, Pi):
        e = theta - th
        return float(e @ Pi @ e)

    metric = metric_projection(rls, Pinv, jd.paper.PHI_MIN, jd.paper.GAMMA_MIN)
    ce = {
        "plant": {"phi": plant[0], "gamma1": plant[1], "gamma2": plant[2], "d": 0},
        "regulator": {
            "p": 0,
            "phi_min": jd.paper.PHI_MIN,
            "gamma_min": jd.paper.GAMMA_MIN,
            "P0": float(P0[i]),
            "theta0": "paper [0.1, 0.4, 0.4] -> L -> [0.5, 0.4, 0.4]",
        },
        "x0": float(x0[i]),
        "step": k,
        "theta": theta,
        "theta_hat_prev": before,
        "zeta_prev": zeta,
        "eta": float(eta),
        "P_k": P_k,
        "rls_estimate": rls,
        "L_estimate": after,
        "metric_projection": metric,
        "V_prev": V(before, Pinv_prev),
        "V_rls": V(rls, Pinv),
        "V_after_L": V(after, Pinv),
        "V_after_metric_projection": V(metric, Pinv),
        "eq32_predicted_V": V(before, Pinv_prev) - eta**2 / (1 + zeta @ P_prev @ zeta),
        "euclid_rls": float(np.sum((theta - rls) ** 2)),
        "euclid_L": float(np.sum((theta - after) ** 2)),
        "kernel_V": [float(tr.V[i, k - 1]), float(tr.V[i, k])],
        "converges": bool(C.outcome_name(tr.x[i]) == "converged"),
    }
    run.report(
        "smallest_counterexample",
        ce,
        text=(
            f"phi = {plant[0]:g}, gamma1 = {plant[1]:g}, gamma2 = {plant[2]:g}, d = p = 0, x0 = {x0[i]:g}, "
            f"P0 = {P0[i]:g}: "
            f"at step {k} V goes {ce['V_prev']:.4g} -> {ce['V_after_L']:.4g} (RLS alone: {ce['V_rls']:.4g} as (32) "
            f"predicts {ce['eq32_predicted_V']:.4g}; metric projection: {ce['V_after_metric_projection']:.4g}); "
            f"|theta - .|^2: RLS {ce['euclid_rls']:.4g}, L {ce['euclid_L']:.4g} ((26) holds); "
            f"converges: {ce['converges']}"
        ),
    )


# --- part 3: the paper's L against the P^-1-metric projection ---------------------------------------------


def metric_projection(z, M, phi_min, gamma_min):
    """argmin over {th_0 >= phi_min, th_i >= 0} of (th - z)' M (th - z), exactly, by enumerating the faces
    of the box (2^n with n = p + 3: small p only). If every psi comes out 0, (22) resets them as L does."""
    n = z.size
    lb = np.concatenate([[phi_min], np.zeros(n - 1)])
    if np.all(z >= lb):
        return z.copy()
    best, best_val = None, np.inf
    for mask in range(1 << n):
        active = np.array([(mask >> j) & 1 for j in range(n)], dtype=bool)
        th = z.copy()
        th[active] = lb[active]
        free = ~active
        if free.any() and active.any():
            th[free] = z[free] - np.linalg.solve(
                M[np.ix_(free, free)], M[np.ix_(free, active)] @ (th[active] - z[active])
            )
        if np.all(th >= lb - 1e-15):
            e = th - z
            val = e @ M @ e
            if val < best_val:
                best, best_val = np.maximum(th, lb), val
    if np.all(best[1:] <= 0.0):
        best[1:] = gamma_min / (n - 1)
    return best


def loop(plant, p, x0, P0, n_steps, *, metric: bool):
    """The closed loop of (5), (8)-(18) for one draw, with L (``metric=False``, as jd.reference) or with the
    P_k^-1-metric projection; returns x and V per step."""
    phi, g1, g2, d = plant
    n = p + 3
    theta = np.zeros(n)
    theta[0], theta[1 + d] = phi, g1
    if d + 2 < n:
        theta[2 + d] = g2
    P = P0 * np.eye(n)
    th = reference.project([0.1] + [0.4] * (p + 2), jd.paper.PHI_MIN, jd.paper.GAMMA_MIN)
    beta = reference.betas(th)
    u = np.zeros(n_steps + d + 2)  # u[j + d + 2] = u_j; zero before step 0
    x, zeta = float(x0), np.zeros(n)
    xs, Vs = np.empty(n_steps), np.empty(n_steps)
    past = lambda k, i: u[k - i + d + 2] if k - i >= 0 else 0.0  # noqa: E731
    for k in range(n_steps):
        eta = x + sum(beta[i] * past(k, i) for i in range(1, p + 2))
        if k > 0:
            Pz = P @ zeta
            P = P - np.outer(Pz, Pz) / (1.0 + zeta @ Pz)
            z = th + P @ zeta * eta
            th = (
                metric_projection(z, np.linalg.inv(P), jd.paper.PHI_MIN, jd.paper.GAMMA_MIN)
                if metric
                else reference.project(z, jd.paper.PHI_MIN, jd.paper.GAMMA_MIN)
            )
            beta = reference.betas(th)
        e = theta - th
        xs[k], Vs[k] = x, e @ np.linalg.solve(P, e)
        eta_hat = x + sum(beta[i] * past(k, i) for i in range(1, p + 2))
        u[k + d + 2] = -th[0] * eta_hat / beta[0]
        zeta = np.array([x] + [past(k, i) for i in range(p + 2)])
        x = phi * x + g1 * past(k, d) + g2 * past(k, d + 1)
        if not np.isfinite(x) or abs(x) > C.DIVERGENCE_BOUND * max(1.0, abs(x0)):
            xs[k + 1 :], Vs[k + 1 :] = np.nan, np.nan
            break
    return xs, Vs


def counterfactual(run, n_steps: int, cases: dict):
    out = {}
    for name, (plant, p, x0, P0) in cases.items():
        row = {}
        for label, metric in (("paper_L", False), ("metric_projection", True)):
            xs, Vs = loop(plant, p, x0, P0, n_steps, metric=metric)
            up = rises(Vs)
            row[label] = {
                "converged": bool(C.outcome_name(xs) == "converged"),
                "n_V_rises": int(up.sum()),
                "final_abs_x": float(np.abs(xs[-1])) if np.isfinite(xs[-1]) else None,
                "diverge_step": int(np.argmax(~np.isfinite(xs))) if not np.all(np.isfinite(xs)) else -1,
            }
        ref = reference.simulate(
            *plant, p, x0, min(n_steps, 80), phi_min=jd.paper.PHI_MIN, gamma_min=jd.paper.GAMMA_MIN, P0=P0
        )["x"]
        mine = loop(plant, p, x0, P0, min(n_steps, 80), metric=False)[0]
        ok = np.isfinite(mine) & np.isfinite(ref)
        row["loop_matches_reference_first_80"] = bool(np.allclose(mine[ok], ref[ok], rtol=1e-9, atol=0))
        out[name] = row
        print(f"  {name}: paper L {row['paper_L']}; metric projection {row['metric_projection']}")
    run.report("counterfactual", out, text=f"{len(out)} cases (above)")


def main(argv=None) -> int:
    args = C.parse_args(__doc__.splitlines()[0], argv)
    run = C.Run("lyapunov", args)
    rng = np.random.default_rng(args.seed)
    n_draws, n_steps, batch = (300, 300, 300) if args.quick else (20000, 600, 1000)
    r, draws = census(run, rng, n_draws, n_steps, batch)
    run.figure(census_figure(r), "lyapunov_rises.png")
    smallest_counterexample(run, 60 if args.quick else 200)
    cases = dict(PINNED) if not args.quick else {k: PINNED[k] for k in list(PINNED)[:2]}
    failed = np.flatnonzero(~r["ok"])
    for j in failed[: 0 if args.quick else 3]:
        if draws["p"][j] <= 4:  # the exact metric projection enumerates 2^(p+3) faces
            pl = jd.discretize(draws["a"][j], draws["b"][j], draws["tau"][j], C.T)
            cases[f"random-draw-{j}"] = (
                (float(pl.phi), float(pl.gamma1), float(pl.gamma2), int(pl.d)),
                int(draws["p"][j]),
                float(draws["x0"][j]),
                jd.paper.P0,
            )
    counterfactual(run, 300 if args.quick else 1000, cases)
    run.finish()
    return 0


if __name__ == "__main__":
    C.main_guard(main)
