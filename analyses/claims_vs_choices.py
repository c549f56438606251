"""The claims as functions of what decides them: Theorem 1, Lemma 1 and the mismatch claim against P0 x0^2, the
initial estimate's psi sum, phi_min and the settling tolerance.

The regulator is not scale invariant (P0 multiplies x0^2 in the first RLS gain, (18)), the paper's theta0 fits
its own example's scale, and phi_min and the settling tolerance are choices the paper leaves open. Each of the
four is varied alone from the package's defaults (P0 = 5, theta0 = [0.1, 0.4, ..., 0.4], phi_min = 0.5,
tolerance 1e-3 |x0|) on the same draws around the paper's example, p = 5, d = 0..5 (the grid), and each level
gives three verdicts with 95 % intervals:

* **Theorem 1** ("the state ... approach[es] zero"): the share of draws that converged (Wilson interval);
* **Lemma 1** ("V_k is non-increasing"): the share of draws on which V (24) rose at least once (Wilson);
* **the mismatch claim** ("the greater the mismatch between p and d, the longer the settling time"): Spearman's
  rho between p - d and the settling step of the converged draws, with a percentile bootstrap interval over
  draws (``BOOTSTRAP`` resamples); rho > 0 is the paper's claim.

Levels: |x0| (``X0``, so P0 x0^2 from 0.2 to 2000, x0 > 0), the psi sum ``S`` of theta0 (``PSI_ENTRIES``
times p + 2, the same in every entry; against the plants' gamma1 + gamma2, whose median is reported), ``PHI_MINS``
(every plant has phi >= 1 > phi_min: Assumption 2 holds throughout), ``TOLERANCES`` (the settle band, relative
to |x0|). Where x0 is not the decider it is the package's U[-5, 5).

    python analyses/claims_vs_choices.py [--quick] [--out DIR]
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

import _common as C

FULL = dict(replicates=150, n_steps=600, bootstrap=400)
QUICK = dict(replicates=8, n_steps=200, bootstrap=50)
P = 5
DELAYS = list(range(P + 1))
X0 = (0.2, 0.63, 2.0, 6.3, 20.0)
#: theta0's psi entry, each of the p + 2 the same: the psi sum S is (p + 2) times it; 0.4 is the paper's.
PSI_ENTRIES = (0.05, 0.1, 0.2, 0.4, 0.8, 1.6)
PHI_MINS = (0.05, 0.1, 0.3, 0.5, 0.8, 0.95)
TOLERANCES = (1e-1, 1e-2, 1e-3, 1e-6, 1e-8)
DECIDERS = {
    "P0 x0^2": "P0 x0^2 (P0 = 5)",
    "psi sum": "psi sum S of theta0",
    "phi_min": "phi_min",
    "tolerance": "settling tolerance (relative to |x0|)",
}


def spec(seed: int, size: dict, *, grid: dict | None = None, regulator=None, settle_tol=C.SETTLE_TOL) -> dict:
    grid = grid or {}
    out = {
        "seed": seed,
        "n_steps": size["n_steps"],
        "T": C.T,
        "plant": C.AROUND_PAPER,
        "regulator": {k: v for k, v in {**C.PAPER_REGULATOR, "p": P, **(regulator or {})}.items() if k not in grid},
        "metrics": {"settle_tol": settle_tol, "divergence_bound": C.DIVERGENCE_BOUND},
        "grid": {"replicates": size["replicates"], **grid, "d": DELAYS},
    }
    if "x0" not in grid:  # a grid axis is set in the grid alone
        out["x0"] = C.X0_AROUND_PAPER
    return out


def bootstrap_rho(mismatch, settle, n_resamples: int, seed: int) -> list:
    """``[rho, low, high]``: Spearman's rho and its 95 % percentile bootstrap interval over draws."""
    rho = C.spearman(mismatch, settle)
    if rho is None:
        return [None, None, None]
    rng = np.random.default_rng(seed)
    resampled = []
    for _ in range(n_resamples):
        pick = rng.integers(0, mismatch.size, mismatch.size)
        value = C.spearman(mismatch[pick], settle[pick])
        if value is not None:
            resampled.append(value)
    low, high = np.quantile(resampled, [0.025, 0.975])
    return [rho, float(low), float(high)]


def verdicts(columns, size: dict, seed: int) -> dict:
    """The three verdicts on one level's draws (``columns`` restricted to them)."""
    converged = columns["outcome"] == C.CONVERGED
    rose = columns["n_lyapunov_increase"] > 0  # every draw here has d <= p: V (24) is defined
    mismatch = (P - columns["d"])[converged].astype(float)
    settle = columns["settle_step"][converged].astype(float)
    return {
        "theorem1_converged": C.rate_of(converged),
        "lemma1_V_rose": C.rate_of(rose),
        "mismatch_rho": bootstrap_rho(mismatch, settle, size["bootstrap"], seed),
    }


def by_axis(results, axis: str, levels, size: dict, seed: int) -> list[dict]:
    out = []
    for level in levels:
        here = results.columns[axis] == level
        out.append({"level": level, **verdicts({k: v[here] for k, v in results.columns.items()}, size, seed)})
    return out


def figure(table: dict) -> Figure:
    fig = Figure(figsize=(14, 9), layout="constrained")
    axes = fig.subplots(3, len(DECIDERS), sharey="row")
    rows = (
        ("theorem1_converged", "Theorem 1: converged, % (Wilson 95%)"),
        ("lemma1_V_rose", "Lemma 1 broken: V rose, % (Wilson 95%)"),
        ("mismatch_rho", "mismatch: rho(p - d, settle) (bootstrap 95%)"),
    )
    for j, (decider, label) in enumerate(DECIDERS.items()):
        levels = table[decider]
        x = np.array([r["x"] for r in levels], float)
        for i, (key, ylabel) in enumerate(rows):
            ax = axes[i, j]
            if key == "mismatch_rho":
                val = np.array([np.nan if r[key][0] is None else r[key][0] for r in levels], float)
                lo = np.array([np.nan if r[key][1] is None else r[key][1] for r in levels], float)
                hi = np.array([np.nan if r[key][2] is None else r[key][2] for r in levels], float)
                ax.axhline(0, color="0.5", lw=0.8)
            else:
                val = 100 * np.array([r[key]["rate"] for r in levels], float)
                lo = 100 * np.array([r[key]["low"] for r in levels], float)
                hi = 100 * np.array([r[key]["high"] for r in levels], float)
            ax.errorbar(x, val, yerr=[val - lo, hi - val], fmt="o-", capsize=3)
            ax.set_xscale("log")
            if j == 0:
                ax.set_ylabel(ylabel, fontsize=9)
            if i == 2:
                ax.set_xlabel(label)
            default = {"P0 x0^2": None, "psi sum": 2.8, "phi_min": 0.5, "tolerance": C.SETTLE_TOL}[decider]
            if default is not None:
                ax.axvline(default, color="C3", ls=":", lw=1)
    fig.suptitle("Each verdict against the choice that decides it (p = 5, d = 0..5; dotted: the package default)")
    return fig


def main(argv=None):
    args = C.parse_args(__doc__.splitlines()[0], argv)
    run = C.Run("claims_vs_choices", args)
    size = QUICK if args.quick else FULL
    table = {}
    results = C.sweep(spec(args.seed, size, grid={"x0": list(X0)}))
    rows = by_axis(results, "x0", X0, size, args.seed)
    table["P0 x0^2"] = [{**r, "x": C.PAPER_REGULATOR["P0"] * r["level"] ** 2} for r in rows]
    results = C.sweep(spec(args.seed, size, grid={"phi_min": list(PHI_MINS)}))
    table["phi_min"] = [{**r, "x": r["level"]} for r in by_axis(results, "phi_min", PHI_MINS, size, args.seed)]
    table["psi sum"], table["tolerance"] = [], []
    gains = None
    for entry in PSI_ENTRIES:
        results = C.sweep(spec(args.seed, size, regulator={"theta0": [0.1] + [entry] * (P + 2)}))
        c = results.columns
        gains = float(np.median(c["gamma1"] + c["gamma2"]))
        table["psi sum"].append({"level": entry, "x": entry * (P + 2), **verdicts(c, size, args.seed)})
    run.report("median gamma1 + gamma2 of the draws", gains, f"{gains:.3f} (the psi sum that fits the plants)")
    for tol in TOLERANCES:
        results = C.sweep(spec(args.seed, size, settle_tol=tol))
        table["tolerance"].append({"level": tol, "x": tol, **verdicts(results.columns, size, args.seed)})
    for decider, levels in table.items():
        for r in levels:
            rho = r["mismatch_rho"]
            rho_text = "undefined" if rho[0] is None else f"{rho[0]:+.2f} [{rho[1]:+.2f}, {rho[2]:+.2f}]"
            run.report(
                f"{decider} = {r['x']:.3g}",
                {k: r[k] for k in ("level", "x", "theorem1_converged", "lemma1_V_rose", "mismatch_rho")},
                f"converged {C.fmt_rate(r['theorem1_converged'])}; V rose {C.fmt_rate(r['lemma1_V_rose'])}; "
                f"rho(p - d, settle) {rho_text}",
            )
    run.figure(figure(table), "claims_vs_choices.png")
    run.finish()


if __name__ == "__main__":
    C.main_guard(main)
