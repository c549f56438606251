"""The claims as a sensitivity to the settings the paper leaves open: phi_min, whether theta_hat_0 passes
through L at k = 0, and the paper's theta_hat_0 against one from a nominal model.

The paper initialises theta_hat_0 = [0.1, 0.4, ..., 0.4]; phi_hat_0 = 0.1 is inside (19)'s set only when
phi_min < 0.1, and (17) applies L only for k > k0. The package's default phi_min = 0.5 therefore lifts
phi_hat_0 to 0.5 at k = 0 (``project_theta0 = true``), a choice of ours, not the paper's. This script
re-runs every claim of analyses/README.md under the 2 x 2 x 2 settings:

* phi_min = 0.05 (consistent with the paper's theta_hat_0) or 0.5 (the package default);
* ``project_theta0`` true (L at k = 0) or false (start from theta_hat_0 itself, as (17) writes it);
* theta_hat_0 the paper's, or from the nominal plant at the centre of the neighbourhood
  (``theta0 = { nominal = { a = 0.5, b = 15 } }``: phi_hat_0 = e^{0.05}, psi summing to about 1.54).

Where theta_hat_0 is already inside L's set (phi_min = 0.05, or the nominal start), L is the identity at
k = 0 and the two ``project_theta0`` rows are the same runs; they are run anyway, as a check.

Per setting: (Theorem 1) the converged share of d <= p draws around the paper's example, p = 1..12;
(mismatch) the Spearman trend of the median and 90th-percentile settling step against p - d at fixed p;
(excursion) the trend of the median peak ratio against d at fixed p; (Lemma 1) the share of d <= p draws
in which V (24) rose; (zero) a paired test, each draw run with its zero stable and mirrored unstable,
McNemar exact on the discordant pairs, at a T in [0, 1.5) where failures occur; and the five pinned
Theorem 1 counterexamples (tests/test_properties.py), run for 3000 steps in ``jd.reference``. A --quick run
covers the phi_min = 0.5 settings only (each setting compiles its own kernels).

    python analyses/defaults.py [--quick] [--out DIR]
"""

from __future__ import annotations

import itertools

import numpy as np
from lyapunov import PINNED  # the Theorem 1 counterexamples of tests/test_properties.py
from mismatch_heatmap import cell_rows, trend

import jaxdelay as jd

import _common as C

FULL = dict(
    p=list(range(1, 13)),
    d=list(range(0, 13)),
    replicates=100,
    n_steps=1000,
    pairs=1000,
    pair_steps=800,
    pinned_steps=3000,
)
QUICK = dict(p=[1, 2, 3], d=[0, 1, 2, 3], replicates=6, n_steps=200, pairs=40, pair_steps=200, pinned_steps=700)
PHI_MINS = (0.05, 0.5)
PROJECT = (True, False)
#: The nominal plant at the centre of the neighbourhood (a in [0, 1), b in [5, 25)).
NOMINAL = {"a": 0.5, "b": 15.0}
THETA0S = ("paper", "nominal")
PAIR_P = 5


def label(phi_min: float, project: bool, theta0: str) -> str:
    return f"phi_min={phi_min:g}, {theta0} theta0, L at k=0: {'yes' if project else 'no'}"


def regulator(phi_min: float, project: bool, theta0: str) -> dict:
    out = {"phi_min": phi_min, "project_theta0": project}
    if theta0 == "nominal":
        out["theta0"] = {"nominal": NOMINAL}
    return out


def claims_sweep(cfg, seed, phi_min, project, theta0) -> dict:
    """Theorem 1, mismatch, excursion and Lemma 1 on one (p, d) sweep around the paper's example."""
    r = C.study(
        seed=seed,
        n_steps=cfg["n_steps"],
        plant=C.AROUND_PAPER,
        regulator=regulator(phi_min, project, theta0),
        grid={"replicates": cfg["replicates"], "p": cfg["p"], "d": cfg["d"]},
    )
    c = r.columns
    inside = c["d"] <= c["p"]
    ok = C.converged(r)
    rows = cell_rows(r)
    med, p90 = (trend(rows, "p", "mismatch", v) for v in ("settle_median", "settle_p90"))
    peak = trend(rows, "p", "d", "peak_ratio_median")
    return {
        "theorem1_converged": C.rate_of(ok[inside]),
        "outcomes_d_le_p": C.outcome_counts(c["outcome"][inside]),
        "mismatch_median": {k: med[k] for k in ("n_positive", "n", "median_spearman")},
        "mismatch_p90": {k: p90[k] for k in ("n_positive", "n", "median_spearman")},
        "excursion_vs_d": {k: peak[k] for k in ("n_positive", "n", "median_spearman")},
        "lemma1_V_rose": C.rate_of(c["n_lyapunov_increase"][inside] > 0),
        "columns": c,
    }


def zero_pairs(cfg, seed) -> dict:
    """The draws of the paired zero test: a T in [0, 1.5), b in [5, 25), d in 0..p, x0 in [-5, 5), ZOH
    sampled with a sub-sample delay fraction (so gamma1, gamma2 > 0)."""
    rng = np.random.default_rng(seed + 11)
    n = cfg["pairs"]
    a, b = rng.uniform(0.0, 15.0, n), rng.uniform(5.0, 25.0, n)
    d = rng.integers(0, PAIR_P + 1, n)
    plant = jd.discretize(a, b, (d + rng.uniform(0.0, 1.0, n)) * C.T, C.T)
    return dict(phi=plant.phi, gamma1=plant.gamma1, gamma2=plant.gamma2, d=d, x0=rng.uniform(-5.0, 5.0, n))


def zero_test(pairs, n_steps, phi_min, project, theta0) -> dict:
    nominal = jd.NominalTheta0(NOMINAL["a"], NOMINAL["b"], C.T) if theta0 == "nominal" else None
    config = jd.RegulatorConfig(
        p=PAIR_P,
        phi_min=phi_min,
        gamma_min=jd.paper.GAMMA_MIN,
        P0=jd.paper.P0,
        theta0=nominal,
        project_theta0=project,
    )
    return C.paired_zero_test(**pairs, config=config, n_steps=n_steps)


def pinned(phi_min, project, theta0, n_steps) -> dict:
    """Each pinned counterexample's outcome under the setting, from the plain-numpy loop ``jd.reference``;
    the nominal start is the true plant's own phi and gamma1 + gamma2 spread over the p + 2 psi entries."""
    out = {}
    for name, ((phi, g1, g2, d), p, x0, P0) in PINNED.items():
        start = [phi] + [(g1 + g2) / (p + 2)] * (p + 2) if theta0 == "nominal" else None
        with np.errstate(all="ignore"):  # a diverging run overflows; outcome_name classifies it
            x = jd.reference.simulate(
                phi,
                g1,
                g2,
                d,
                p,
                x0,
                n_steps,
                phi_min=phi_min,
                gamma_min=jd.paper.GAMMA_MIN,
                P0=P0,
                theta0=start,
                project_theta0=project,
            )["x"]
        out[name] = str(C.outcome_name(x))
    return out


def figure(table: dict):
    """Theorem 1's converged share and Lemma 1's V-rose share per setting, Wilson 95% bars."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 5.2), layout="constrained")
    left, right = fig.subplots(1, 2, sharey=True)
    names = list(table)
    y = np.arange(len(names))
    for ax, key, xlabel in (
        (left, "theorem1_converged", "converged, % of d <= p draws (Theorem 1)"),
        (right, "lemma1_V_rose", "V (24) rose at least once, % of d <= p draws (Lemma 1)"),
    ):
        r = np.array([[table[n][key][f] for f in ("rate", "low", "high")] for n in names]) * 100
        ax.errorbar(r[:, 0], y, xerr=np.abs(r[:, 1:].T - r[:, 0]), fmt="o", capsize=3)
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
    left.set_yticks(y, names, fontsize=8)
    fig.suptitle("The claims under the settings the paper leaves open: random plants around its example, p = 1..12")
    return fig


def main(argv=None) -> int:
    args = C.parse_args(__doc__.splitlines()[0], argv)
    run = C.Run("defaults", args)
    cfg = QUICK if args.quick else FULL
    run.report("setup", {**cfg, "nominal": NOMINAL, "pair_p": PAIR_P})
    pairs = zero_pairs(cfg, args.seed)
    table, columns = {}, {}
    phi_mins = PHI_MINS[1:] if args.quick else PHI_MINS
    for phi_min, theta0, project in itertools.product(phi_mins, THETA0S, PROJECT):
        key = label(phi_min, project, theta0)
        row = claims_sweep(cfg, args.seed, phi_min, project, theta0)
        columns[key] = row.pop("columns")
        row["zero_paired"] = zero_test(pairs, cfg["pair_steps"], phi_min, project, theta0)
        row["pinned_counterexamples"] = pinned(phi_min, project, theta0, cfg["pinned_steps"])
        table[key] = row
        print(
            f"{key}: Theorem 1 {C.fmt_rate(row['theorem1_converged'], 2)}; V rose "
            f"{C.fmt_rate(row['lemma1_V_rose'])}; zero {row['zero_paired']['only_stable_converged']} vs "
            f"{row['zero_paired']['only_unstable_converged']} (p = {row['zero_paired']['mcnemar_p']:.3g}); "
            f"pinned {row['pinned_counterexamples']}",
            flush=True,
        )
    run.report("table", table, text=f"{len(table)} settings (above)")
    # Where theta_hat_0 is inside L's set, L at k = 0 is the identity: both project_theta0 runs must agree.
    identical = {}
    for phi_min, theta0 in itertools.product(phi_mins, THETA0S):
        on, off = columns[label(phi_min, True, theta0)], columns[label(phi_min, False, theta0)]
        identical[f"phi_min={phi_min:g}, {theta0} theta0"] = all(
            np.array_equal(on[k], off[k]) for k in ("outcome", "settle_step", "peak_abs_x")
        )
    run.report("project_theta0_makes_no_difference", identical)
    run.figure(figure(table), "defaults_sensitivity.png")
    run.finish()
    return 0


if __name__ == "__main__":
    C.main_guard(main)
